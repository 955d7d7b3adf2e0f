"""Three species with size distributions end to end, and the "large" class as a diameter
threshold.

A tiny float64 case (tests/cases.py's TINY): 60 particles on the small chute cut to 9 cm with
the insertion face at 7 cm, 2500 steps of 2e-5 s. Its species: 2 mm beads, a normal 3 +- 0.3 mm
and a log-normal 3.5 +- 0.4 mm by mass (smallest 2 mm, so that dt = 2e-5 s stays below a fifth
of the Rayleigh time).
"""

import numpy as np
import pytest
from cases import SMALL, TINY

from jaxchute import driver, observables
from jaxchute import engine as sim
from jaxchute import objective as obj
from jaxchute.cli import main
from jaxchute.config import load_config, replace
from jaxchute.estimators import scalars_of
from jaxchute.insertion import make_inflow
from jaxchute.model import build, case_inputs
from jaxchute.results import load_results

OVERRIDES = [
    *TINY,
    # the column releases all 60 within 17 ms; the stream's second packet comes at 33 ms, too late
    # for enough of them to leave in the 0.05 s
    'insertion.mode="column"',
]
THREE = (
    'species=[{name = "small", diameter = 0.002, mass_fraction = 0.3}, '
    '{name = "normal", distribution = "normal", diameter = 0.003, sigma = 0.0003, mass_fraction = 0.4}, '
    '{name = "lognormal", distribution = "lognormal", diameter = 0.0035, sigma = 0.0004, mass_fraction = 0.3}]'
)
STORED = [o.name for o in observables.stored()]


def test_three_species_sweep_writes_its_figures(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    argv = ["sweep", str(SMALL), "--angles", "60", "--seeds", "0,1", "--out", "s.h5", "--figures", "figs"]
    for o in [*OVERRIDES, THREE, "analysis.large_diameter=0.003"]:
        argv += ["--set", o]
    assert main(argv) == 0
    capsys.readouterr()
    for name in ("segregation_vs_angle", "velocity_by_species_60deg", "exit_time_hist_60deg", "phi_large_exit_60deg"):
        assert (tmp_path / "figs" / f"{name}.png").stat().st_size > 0, name
    runs, _ = load_results(tmp_path / "s.h5")
    cfg = load_config(SMALL, [*OVERRIDES, THREE])
    assert len(runs) == 2 and all(r.n_exited > 0 for r in runs)
    for r in runs:
        assert np.shape(r.series["velocity_mean_by_species"])[1] == 3
        # each exit keeps its own diameter, within its species' bounds
        for k, s in enumerate(cfg.species):
            d = r.exit_diameter[r.exit_species == k]
            lo, hi = s.bounds if s.bounds else (s.diameter, s.diameter)
            assert np.all((d >= lo) & (d <= hi)), s.name
        assert len(np.unique(r.exit_diameter[r.exit_species > 0])) == np.sum(r.exit_species > 0)
        # S and S_w of the file: the exits at least 3 mm big are "large"
        again = observables.summarize_exits(
            r.exit_time, r.exit_diameter, r.exit_diameter >= 0.003, r.extra_attrs["phi_bar"], 0.05
        )
        for name in STORED:
            np.testing.assert_array_equal(getattr(r, name), again[name], err_msg=name)
        np.testing.assert_array_equal(r.exit_is_large, r.exit_diameter >= 0.003)


@pytest.fixture(scope="module")
def two_species_run():
    config = load_config(SMALL, OVERRIDES)
    model = build(config)
    (run,), capacities = driver.run(model, [driver.Case(case_inputs(model, 60.0), make_inflow(config, seed=0))])
    return config, run, capacities


def test_a_diameter_threshold_equals_the_species_it_separates(two_species_run):
    """2 and 3 mm beads: "large" as d >= 2.5 mm is "large" as the 3 mm species, the same bits for
    S, S_w, their noise floors, and the smooth twins the optimiser minimises."""
    by_species, run, capacities = two_species_run
    by_size = replace(by_species, analysis={"large_diameter": 0.0025})
    a, b = sim.collect(by_species, run, capacities), sim.collect(by_size, run, capacities)
    assert a.n_exited > 10
    for name in [*STORED, "n_exited"]:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    np.testing.assert_array_equal(a.exit_is_large, b.exit_is_large)
    assert a.extra_attrs["phi_bar"] == b.extra_attrs["phi_bar"]
    assert scalars_of(a, by_species) == scalars_of(b, by_size)
    state, particles = run.state, run.particles
    smooth = obj.exits_of(state, particles, 2), obj.exits_of(state, particles, 2, large_diameter=0.0025)
    np.testing.assert_array_equal(smooth[0].large, smooth[1].large)
    assert float(smooth[0].phi_bar) == float(smooth[1].phi_bar)
