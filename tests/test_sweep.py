"""The vmapped sweep (jaxchute.sweep, design.md part 7): each case equals its single run, the
batch rebuilds its lists no more often than its cases would together and at least as often as
the busiest one, sharding over devices changes nothing (each device rebuilds for its own
cases), and `jaxchute sweep` writes the runs.

A tiny float64 case (tests/test_run.py's idea, cut further): 60 particles on the small chute cut
to 9 cm with the insertion face at 7 cm, 2500 steps of 2e-5 s; the first particles exit at
about 0.046 s (26 of 60 at 60 degrees, 12 at 45 by t_end = 0.05 s).
"""

import dataclasses
import json
import os
import socket
import subprocess
import sys

import h5py
import numpy as np
import pytest
from cases import SMALL, TINY

from jaxchute import engine as sim
from jaxchute import in_play
from jaxchute.cli import main
from jaxchute.config import load_config
from jaxchute.model import build
from jaxchute.results import load_results
from jaxchute.room import Capacities
from jaxchute.sweep import case_bytes, default_batch_size, pad_cases, run_cases, sweep

OVERRIDES = TINY
ANGLES, SEEDS = [45.0, 60.0], [0, 1]
SCALARS = (
    "angle_deg",
    "seed",
    "n_inserted",
    "n_exited",
    "n_lost",
    "segregation_intensity",
    "segregation_intensity_weighted",
    "segregation_noise_floor",
)
EXITS = ("exit_time", "exit_species", "exit_velocity", "exit_release_time")
# A case must give the same bits in a batch as alone (driver.py): the batch rebuilds its lists
# at other steps and holds its subsets in other sizes, but canonical lists sum every force in
# one order, and reproducible mode (tests/conftest.py) leaves out the FMA contractions that
# would round a batched program differently. So the comparisons below are exact.


@pytest.fixture(scope="module")
def config():
    return load_config(SMALL, OVERRIDES)


@pytest.fixture(scope="module")
def batch(config):
    return sweep(config, ANGLES, SEEDS, batch_size=4)  # the 4 cases side by side in one batch


@pytest.fixture(scope="module")
def singles(config):
    return {(a, s): sim.simulate(config, angle_deg=a, seed=s) for a in ANGLES for s in SEEDS}


def _assert_same(r, s, what=""):
    """r and s are the same run, to the last bit."""
    for key in SCALARS:
        np.testing.assert_array_equal(getattr(r, key), getattr(s, key), err_msg=f"{what} {key}")  # NaN == NaN
    for key in EXITS:
        np.testing.assert_array_equal(getattr(r, key), getattr(s, key), err_msg=f"{what} {key}")
    assert r.series.keys() == s.series.keys(), what
    for key in s.series:
        np.testing.assert_array_equal(
            np.asarray(r.series[key]), np.asarray(s.series[key]), err_msg=f"{what} series {key}"
        )


def test_order_and_each_case_equals_its_single_run(batch, singles):
    assert [(r.angle_deg, r.seed) for r in batch] == [(a, s) for a in ANGLES for s in SEEDS]
    assert sum(r.n_exited for r in batch) > 0  # the comparison covers exits
    for r in batch:
        s = singles[(r.angle_deg, r.seed)]
        _assert_same(r, s, what=f"{r.angle_deg} deg seed {r.seed}")
        assert r.completed == s.completed and r.extra_attrs["n_steps"] == s.extra_attrs["n_steps"]


@pytest.mark.slow
def test_the_small_case_in_a_batch_equals_its_single_run_to_the_bit():
    """configs/small.toml (150 particles, float32, 0.3 s) at two angles: the two cases side by side hold
    subsets of other sizes, with other fillers, and rebuild at other steps than alone; every
    number, the series' means included, is the same to the last bit."""
    small = load_config(SMALL, ["run.t_end=0.3"])
    together = run_cases(small, [(30.0, 0), (45.0, 1)], batch_size=2)
    assert all(r.n_exited > 50 for r in together)
    for r in together:
        _assert_same(r, sim.simulate(small, angle_deg=r.angle_deg, seed=r.seed), what=f"small {r.angle_deg} deg")


def test_batch_rebuilds_no_more_than_its_cases_together(batch, singles):
    counts = [s.extra_attrs["n_rebuilds"] for s in singles.values()]
    n_batch = batch[0].extra_attrs["n_rebuilds"]
    print(f"rebuilds: batch {n_batch}, single runs {counts} (sum {sum(counts)}, max {max(counts)})")
    assert max(counts) <= n_batch <= sum(counts)
    # every case's count is the batch's (no case finished early in this short run)
    assert all(r.extra_attrs["n_rebuilds"] == n_batch for r in batch)
    assert all(r.extra_attrs["sweep_n_slots"] == 4 for r in batch)


def test_pad_cases():
    assert pad_cases(4, 1) == [0, 1, 2, 3]
    assert pad_cases(4, 4) == [0, 1, 2, 3]
    assert pad_cases(2, 4) == [0, 1, 1, 1]
    assert pad_cases(5, 4) == [0, 1, 2, 3, 4, 4, 4, 4]


_SHARDED = """
import json, sys
import jaxchute
jaxchute.configure()
import jax
from jaxchute.config import load_config
from jaxchute.sweep import sweep
assert len(jax.devices()) == 4, jax.devices()
cfg = load_config(sys.argv[1], json.loads(sys.argv[2]))
out = {}
for name, angles, seeds in (("full", [45.0, 60.0], [0, 1]), ("padded", [45.0, 60.0], [0])):
    out[name] = [{"angle_deg": r.angle_deg, "seed": r.seed, "n_inserted": r.n_inserted,
                  "n_exited": r.n_exited, "n_lost": r.n_lost,
                  "segregation_intensity": r.segregation_intensity,
                  "segregation_intensity_weighted": r.segregation_intensity_weighted,
                  "segregation_noise_floor": r.segregation_noise_floor,
                  "exit_time": r.exit_time.tolist(), "exit_species": r.exit_species.tolist(),
                  "exit_velocity": r.exit_velocity.tolist(),
                  "exit_release_time": r.exit_release_time.tolist(),
                  "series": {k: v.tolist() for k, v in r.series.items()},
                  "n_devices": r.extra_attrs["sweep_n_devices"],
                  "n_rebuilds": r.extra_attrs["n_rebuilds"]} for r in sweep(cfg, angles, seeds)]
print("JSON" + json.dumps(out))
"""


class _Loaded:
    def __init__(self, d):
        for k, v in d.items():
            setattr(self, k, v)
        for k in ("exit_time", "exit_velocity", "exit_release_time"):
            setattr(
                self,
                k,
                np.asarray(d[k], np.float64).reshape(-1, 3) if k == "exit_velocity" else np.asarray(d[k], np.float64),
            )
        self.exit_species = np.asarray(d["exit_species"])
        self.series = {
            k: np.asarray([np.nan if x is None else x for x in v] if np.ndim(v) == 1 else v, dtype=np.float64)
            for k, v in d["series"].items()
        }


@pytest.mark.slow
def test_sharded_over_4_devices_equals_unsharded(batch, singles):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    proc = subprocess.run(
        [sys.executable, "-c", _SHARDED, str(SMALL), json.dumps(OVERRIDES)],
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = next(x for x in proc.stdout.splitlines() if x.startswith("JSON"))
    out = json.loads(line[4:])
    by_case = {(r.angle_deg, r.seed): r for r in batch}
    assert [(d["angle_deg"], d["seed"]) for d in out["full"]] == list(by_case)
    assert [(d["angle_deg"], d["seed"]) for d in out["padded"]] == [(45.0, 0), (60.0, 0)]
    for d in out["full"]:
        r = by_case[(d["angle_deg"], d["seed"])]
        assert d["n_devices"] == 4
        # one case per device, each deciding its own rebuilds: those of the case alone
        assert d["n_rebuilds"] == singles[(d["angle_deg"], d["seed"])].extra_attrs["n_rebuilds"]
        _assert_same(_Loaded(d), r, what=f"sharded {d['angle_deg']} deg seed {d['seed']}")
    for d in out["padded"]:  # 2 cases padded to 4: the padding changes nothing and is dropped
        _assert_same(
            _Loaded(d), by_case[(d["angle_deg"], d["seed"])], what=f"padded {d['angle_deg']} deg seed {d['seed']}"
        )


def test_cli_sweep_writes_runs_and_prints_table(batch, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    argv = ["sweep", str(SMALL), "--angles", "45,60", "--seeds", "0,1", "--out", "s.h5", "--figures", "figs"]
    for o in OVERRIDES:
        argv += ["--set", o]
    assert main(argv) == 0
    out, err = capsys.readouterr()
    lines = out.splitlines()
    assert lines[0].split() == ["angle_deg", "seed", "n_exited", "n_lost", "S", "S_w", "noise_floor"]
    rows = [x.split() for x in lines[1:5]]
    assert [(float(r[0]), int(r[1]), int(r[2]), int(r[3])) for r in rows] == [
        (r.angle_deg, r.seed, r.n_exited, r.n_lost) for r in batch
    ]
    assert "wrote s.h5" in out and "4 cases" in err
    # the per-angle table: mean +- spread (sample std over the two seeds) of S, S_w, noise floor
    at = lines.index("mean +- spread (std) over seeds:")
    assert lines[at + 1].split() == ["angle_deg", "seeds", "S", "S_w", "noise_floor", "noise_floor_w"]
    for row, angle in zip(lines[at + 2 : at + 4], (45.0, 60.0)):
        cells = row.split()
        runs = [r for r in batch if r.angle_deg == angle]
        assert float(cells[0]) == angle and int(cells[1]) == 2
        s = [r.segregation_intensity_weighted for r in runs]
        assert float(cells[5]) == pytest.approx(np.mean(s), rel=1e-3)  # printed to 4 digits
        assert float(cells[7]) == pytest.approx(np.std(s, ddof=1), rel=1e-3, abs=1e-4)
    assert "figures to figs" in out
    assert (tmp_path / "figs" / "segregation_vs_angle.png").exists()
    with h5py.File(tmp_path / "s.h5") as f:
        runs = sorted(f["runs"])
        assert len(runs) == 4
        assert [(float(f["runs"][k].attrs["angle_deg"]), int(f["runs"][k].attrs["seed"])) for k in runs] == [
            (r.angle_deg, r.seed) for r in batch
        ]
        assert f.attrs["command"].startswith("jaxchute sweep")
        for k, r in zip(runs, batch):
            np.testing.assert_array_equal(f["runs"][k]["exit_time"][()], r.exit_time)


def test_two_slots_taking_the_cases_in_turn_equal_one_batch(batch, config):
    parts = run_cases(config, [(r.angle_deg, r.seed) for r in batch], batch_size=2)
    assert all(r.extra_attrs["sweep_n_slots"] == 2 for r in parts)
    for r, s in zip(parts, batch):
        _assert_same(r, s, what=f"2 slots, {r.angle_deg} deg seed {r.seed}")
    # two cases at a time decide their rebuilds for themselves only
    assert all(r.extra_attrs["n_rebuilds"] <= batch[0].extra_attrs["n_rebuilds"] for r in parts)


@pytest.mark.slow
def test_a_slot_takes_the_next_case_when_its_case_ends(config, singles):
    """One slot, three cases of different lengths: a case that empties its chute ends there and
    the next starts in its slot at once; each equals its single run."""
    short = load_config(SMALL, OVERRIDES[:2] + ["run.t_end=0.08"] + OVERRIDES[3:] + ["insertion.n_particles=20"])
    cases = [(60.0, 0), (45.0, 1), (60.0, 1)]
    got = run_cases(short, cases, batch_size=1)
    alone = [sim.simulate(short, angle_deg=a, seed=s) for a, s in cases]
    assert sum(r.completed for r in alone) >= 2  # cases that end early, so slots change hands
    for r, s in zip(got, alone):
        assert r.extra_attrs["sweep_n_slots"] == 1
        _assert_same(r, s, what=f"queued {r.angle_deg} deg seed {r.seed}")
        assert r.completed == s.completed


def test_two_slots_ending_together_with_one_case_waiting():
    """Two slots whose cases end at the same chunk boundary (the same case twice) with one case
    left to take: it takes one slot and the other runs on empty (the driver used to pop from the
    empty queue for the second slot); the queued case equals its run alone."""
    short = load_config(SMALL, OVERRIDES[:2] + ["run.t_end=0.08"] + OVERRIDES[3:] + ["insertion.n_particles=20"])
    cases = [(60.0, 0), (60.0, 0), (45.0, 1)]
    got = run_cases(short, cases, batch_size=2)
    _assert_same(got[0], got[1], what="the same case in two slots")
    _assert_same(got[2], sim.simulate(short, angle_deg=45.0, seed=1), what="the queued case")


@pytest.mark.slow
def test_a_slot_takes_the_next_case_with_the_lists_grown(config):
    """One slot, two cases, lists that start too small (room for one pair, two particles per row
    of cells): the first case's lists grow, the second starts in the slot with the grown sizes,
    and each equals its single run."""
    # the column inflow, with which this case was sized: its lists overflow twice (with the
    # stream's packets, once)
    tight = load_config(
        SMALL,
        OVERRIDES[:2] + ["run.t_end=0.06"] + OVERRIDES[3:] + ["insertion.n_particles=59", 'insertion.mode="column"'],
    )
    model = build(tight)
    small = dataclasses.replace(Capacities.initial(model), row=2, pairs=tuple((s, 1) for s in in_play.sizes(model.n)))
    cases = [(60.0, 0), (60.0, 1)]
    got = run_cases(tight, cases, batch_size=1, capacities=small)
    assert got[0].extra_attrs["n_overflows"] >= 2
    assert got[1].extra_attrs["cell_capacity"] > 2 and got[1].extra_attrs["neighbor_capacity"] > 8
    for r, (a, s) in zip(got, cases):
        _assert_same(r, sim.simulate(tight, angle_deg=a, seed=s), what=f"grown lists, {a} deg seed {s}")


def test_default_batch_size_is_what_fits_in_memory(config):
    model = build(config)

    class Device:
        platform = "gpu"

        def memory_stats(self):
            return {"bytes_limit": 10 * case_bytes(model) + 1}

    assert default_batch_size(model, [Device(), Device()]) == 20  # 10 per device, 2 devices


def test_default_batch_on_cpu_holds_2000_particles_per_device(config):
    import jax

    cpus = jax.devices("cpu")
    model = build(config)  # 60 particles a case
    assert default_batch_size(model, cpus) == (2000 // 60) * len(cpus)

    class Paper:
        n = 2000

    assert default_batch_size(Paper(), cpus) == len(cpus) == default_batch_size(Paper(), cpus[:1]) * len(cpus)


def _free_port():
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_cli_sweep_distributed_over_two_processes(batch, tmp_path):
    """Two local processes started with jax.distributed share the 4 cases; process 0 merges."""
    out = tmp_path / "d.h5"
    argv = [
        sys.executable,
        "-m",
        "jaxchute",
        "sweep",
        str(SMALL),
        "--angles",
        "45,60",
        "--seeds",
        "0,1",
        "--out",
        str(out),
        "--distributed",
    ] + [a for o in OVERRIDES for a in ("--set", o)]
    port = _free_port()
    procs = [
        subprocess.Popen(
            argv,
            env=dict(
                os.environ,
                JAX_PLATFORMS="cpu",
                JAXCHUTE_COORDINATOR=f"localhost:{port}",
                JAXCHUTE_NUM_PROCESSES="2",
                JAXCHUTE_PROCESS_ID=str(p),
            ),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for p in (0, 1)
    ]
    outputs = [p.communicate(timeout=900) for p in procs]
    for p, (_stdout, stderr) in zip(procs, outputs):
        assert p.returncode == 0, stderr[-3000:]
    assert "process 1 of 2: 2 of them" in outputs[1][1]
    assert f"wrote {out}" in outputs[0][0]
    runs, attrs = load_results(out)
    assert [(r.angle_deg, r.seed) for r in runs] == [(r.angle_deg, r.seed) for r in batch]
    for r, s in zip(runs, batch):
        _assert_same(r, s, what=f"distributed {r.angle_deg} deg seed {r.seed}")
    assert sorted(x.name for x in tmp_path.iterdir()) == ["d.h5"]  # the part files are gone
