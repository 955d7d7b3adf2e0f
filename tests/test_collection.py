"""The study's experiment (docs/physics.md, "The experiment"): the collection box level in the
lab, its partitions, Eq. 1, and a run of configs/experiment.toml."""

import math
from pathlib import Path

import numpy as np
import pytest

from jaxchute import collection, contact, validation
from jaxchute.config import ConfigError, load_config
from jaxchute.insertion import Inflow, species_counts
from jaxchute.model import build, case_inputs
from jaxchute.walls import lab_axes, up_of

ROOT = Path(__file__).resolve().parent.parent
EXPERIMENT = ROOT / "configs" / "experiment.toml"


def test_eq1_against_a_hand_computed_case():
    # partition 0: a small and a large bead, partition 1: two small ones, partition 2: empty,
    # and a large bead outside the box (-1), which counts in phi_0 only
    partition = [0, 0, 1, 1, -1]
    species = [0, 1, 0, 0, 1]
    volume = [8.0, 27.0, 8.0, 8.0, 27.0]  # d^3 of 2 and 3 (mm): only ratios enter
    s, counts, phi, phi0 = collection.segregation_intensity_expt(partition, species, volume, 3, 2)
    # phi_0 (large) = 54 / 78 = 9/13; partition 0: 27/35; partition 1: 0; partition 2 has none
    expected = math.sqrt(((27 / 35 - 9 / 13) ** 2 + (0 - 9 / 13) ** 2) / 2)
    assert s[1] == pytest.approx(expected, rel=1e-14)
    assert s[0] == pytest.approx(expected, rel=1e-14)  # two species: the same deviations
    assert phi0 == pytest.approx([4 / 13, 9 / 13], rel=1e-14)
    assert counts.tolist() == [[1, 1], [2, 0], [0, 0]]
    assert np.isnan(phi[2]).all()


def test_the_experiment_config_has_28_small_and_21_large_beads():
    cfg = load_config(EXPERIMENT)
    assert species_counts(cfg).tolist() == [28, 21]
    assert cfg.collection.enabled


def test_partition_of_lab_positions():
    cfg = load_config(EXPERIMENT)
    box = cfg.collection
    angle = 37.0
    axes = np.asarray(lab_axes(up_of(angle)))  # rows e_x, e_h, e_v
    pivot = np.array(collection.pivot(cfg))
    width = box.length / box.n_partitions
    lab = np.array(
        [
            [0.0, box.start + 0.5 * width, -box.drop + 0.002],  # over partition 0
            [0.01, box.start + 3.5 * width, -box.drop + 0.002],  # partition 3
            [0.0, box.start + box.length - 1e-4, -box.drop + 0.05],  # the last
            [0.06, box.start + 0.5 * width, -box.drop + 0.002],  # beside the box: none
            [0.0, box.start + 0.5 * width, 0.01],  # above its walls: none
        ]
    )
    position = pivot + lab @ axes
    assert collection.partition_of(position, cfg, angle).tolist() == [0, 3, box.n_partitions - 1, -1, -1]
    assert collection.lab_coordinates(position, cfg, angle) == pytest.approx(lab, abs=1e-15)


def test_box_floor_is_level_in_the_lab():
    """The floor's contact normal is `up` (against gravity) at every angle."""
    cfg = load_config(EXPERIMENT)
    floor = collection.walls(cfg)[0]
    for angle in (15.0, 60.0):
        up = up_of(angle)
        point = np.array(collection.pivot(cfg)) + np.asarray(lab_axes(up)).T @ [0.0, 0.1, -cfg.collection.drop + 0.001]
        overlap, normal = floor.contact(np.array([point]), np.array([0.0015]), up)
        assert float(overlap[0]) == pytest.approx(0.0005, abs=1e-15)
        # the normal is (p - q) / |p - q| of positions ~1.3 m apart by 1 mm: round-off 1.3 * 2.2e-16 / 1e-3
        assert np.asarray(normal[0]) == pytest.approx(up, abs=1e-12)


@pytest.mark.parametrize("angle", [15.0, 60.0])
def test_bead_resting_on_the_box_floor_has_the_hertz_overlap(angle):
    """A 3 mm bead set down on the floor at rest settles, float64, at the Hertz overlap of its
    weight, delta = (3 m g / (4 E* sqrt(R)))^(2/3), and does not move along the floor."""
    cfg = load_config(EXPERIMENT, ["run.precision=float64", "insertion.n_particles=1", "run.record_every=1"])
    model = build(cfg)
    radius = 0.0015
    up = up_of(angle)
    box = cfg.collection
    # lab (X, H, V): just touching the floor, amid partition 4 (1.5 cm from its dividers)
    start = [0.0, box.start + 4.5 * box.length / box.n_partitions, -box.drop + radius]
    position = np.array(collection.pivot(cfg)) + np.asarray(lab_axes(up)).T @ start
    inflow = Inflow(np.array([1]), np.array([2 * radius]), np.zeros(1), position[None], np.zeros((1, 3)))
    n_steps = 5000  # 0.05 s: 25 periods of the contact's oscillation (2 ms), damped by e = 0.3
    x, v, _, _ = validation._trajectory(model, inflow, case_inputs(model, angle).gravity, n_steps)
    lab = collection.lab_coordinates(x[-1, 0], cfg, angle)
    overlap = radius - (lab[2] + box.drop)

    m, w = cfg.material, cfg.wall
    youngs = contact.effective_youngs_modulus(m.youngs_modulus, m.poisson_ratio, w.youngs_modulus, w.poisson_ratio)
    weight = m.density * 4 / 3 * math.pi * radius**3 * 9.81
    hertz = (3 * weight / (4 * youngs * math.sqrt(radius))) ** (2 / 3)
    # statics: 4/3 E* sqrt(R delta) delta = m g exactly once the damped oscillation has died out
    # (amplitude e^-49 of the first 1.7 um after 0.05 s); float64 positions of ~1.3 m resolve
    # 3e-16 m, 2e-10 of the overlap: 1e-6 leaves a wide margin and would see any tilt or offset
    assert overlap == pytest.approx(hertz, rel=1e-6)
    # a floor tilted with the chute would have it rolling at 5/7 g sin(theta), ~1 m/s by now
    assert np.linalg.norm(v[-1, 0]) < 1e-9
    assert lab[:2] == pytest.approx(start[:2], abs=1e-12)


@pytest.mark.parametrize(
    "override, words",
    [
        ('collection.direction="diagonal"', ["collection.direction", "diagonal", "along", "across"]),
        ("collection.n_partitions=200", ["collection.n_partitions", "200", "n_partitions <"]),
        ("collection.wall_height=0.2", ["collection.wall_height", "0.2", "wall_height <= drop"]),
        ("collection.divider_height=0.15", ["collection.divider_height", "0.15", "divider_height <="]),
        ("collection.enabled=1", ["collection.enabled", "boolean"]),
    ],
)
def test_bad_collection_input_is_one_line_naming_key_value_and_allowed(override, words):
    with pytest.raises(ConfigError) as err:
        load_config(EXPERIMENT, [override])
    message = str(err.value)
    assert "\n" not in message
    for word in words:
        assert word in message


def test_a_config_without_collection_writes_no_collection_section():
    from jaxchute.config import config_to_toml

    assert "[collection]" not in config_to_toml(load_config(ROOT / "configs" / "small.toml"))
    assert "[collection]" in config_to_toml(load_config(EXPERIMENT))


@pytest.fixture(scope="module")
def experiment_run(tmp_path_factory):
    """configs/experiment.toml at 45 degrees, seed 1 (float32, about a minute here)."""
    import jaxchute
    from jaxchute.results import load_results, write_results

    cfg = load_config(EXPERIMENT)
    results = jaxchute.simulate(cfg, angle_deg=45.0, seed=1)
    path = write_results(tmp_path_factory.mktemp("expt") / "expt.h5", [results], command="test")
    return cfg, results, load_results(path).runs[0]


@pytest.mark.slow
def test_experiment_run_ends_with_the_beads_at_rest_in_the_box(experiment_run):
    cfg, results, _ = experiment_run
    box = results.collection
    assert results.completed, results.message
    # every bead in the box crossed z = L (its exit time is kept); the others were lost, over
    # the rim in the chute or out of the box
    assert results.n_exited >= box["n_collected"]
    assert box["n_collected"] + results.n_lost == 49
    assert box["counts"].sum() == box["n_collected"]
    assert box["resting"].sum() == box["n_collected"]
    # every bead in the box lies on its floor or on other beads: below the dividers' top plus a bead
    v = box["position_lab"][box["partition"] >= 0, 2]
    assert np.all(v < -cfg.collection.drop + cfg.collection.divider_height + 0.006)


@pytest.mark.slow
def test_experiment_run_reports_eq1_and_reads_back(experiment_run):
    cfg, results, loaded = experiment_run
    box = results.collection
    volume = np.array([s.diameter for s in cfg.species])[box["species"]] ** 3
    s, counts, _, _ = collection.segregation_intensity_expt(box["partition"], box["species"], volume, 10, 2)
    assert results.extra_attrs["segregation_intensity_expt"] == pytest.approx(s[1], rel=1e-12)
    assert loaded.extra_attrs["segregation_intensity_expt"] == results.extra_attrs["segregation_intensity_expt"]
    assert np.array_equal(loaded.collection["counts"], counts)
    assert np.array_equal(loaded.collection["partition"], box["partition"])


def _stl_vertices(path):
    return np.array(
        [[float(v) for v in line.split()[1:]] for line in path.read_text().splitlines() if "vertex" in line]
    )


def test_export_liggghts_writes_the_box_level_at_the_angle(tmp_path):
    from jaxchute.liggghts import write_deck

    cfg = load_config(EXPERIMENT)
    angle = 50.0
    deck = write_deck(cfg, angle, 0, tmp_path).read_text()
    walls = collection.walls(cfg)
    assert len(walls) == 5 + cfg.collection.n_partitions - 1  # floor, 4 sides, the dividers
    assert f"n_meshes {2 + len(walls)}" in deck
    assert "write_dump all custom final_dump.txt" in deck
    floor = collection.lab_coordinates(_stl_vertices(tmp_path / "box_floor.stl"), cfg, angle)
    # the STL's 12-digit vertices: level to 1e-12 m, at the floor's height, over the box's extent
    assert floor[:, 2] == pytest.approx(-cfg.collection.drop, abs=1e-12)
    box = cfg.collection
    assert floor[:, 1].min() == pytest.approx(box.start, abs=1e-12)
    assert floor[:, 1].max() == pytest.approx(box.start + box.length, abs=1e-12)
    assert np.abs(floor[:, 0]).max() == pytest.approx(box.width / 2, abs=1e-12)
