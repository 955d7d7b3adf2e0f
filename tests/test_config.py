"""jaxchute.config: defaults, files, round trip, overrides and every ConfigError case."""

import dataclasses
import math
from pathlib import Path

import pytest

from jaxchute.config import (
    DT_FRACTION,
    SCHEMA,
    Config,
    ConfigError,
    Insertion,
    Run,
    Species,
    apply_overrides,
    config_from_dict,
    config_to_dict,
    config_to_toml,
    load_config,
    parse_override,
    rayleigh_time,
    rayleigh_time_of,
    replace,
    validate,
)

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.toml"
SMALL = ROOT / "configs" / "small.toml"
PACKAGED = ROOT / "jaxchute" / "data" / "paper.toml"


def _raises(match_parts, fn, *args, **kwargs):
    """fn raises ConfigError whose one-line message contains every part."""
    with pytest.raises(ConfigError) as info:
        fn(*args, **kwargs)
    msg = str(info.value)
    assert "\n" not in msg
    for part in match_parts:
        assert part in msg, f"{part!r} not in {msg!r}"
    return msg


def _with(**sections):
    """config_from_dict of the paper case with some keys changed."""
    d = config_to_dict(Config())
    for section, updates in sections.items():
        if section == "species":
            d["species"] = updates
        else:
            d[section].update(updates)
    return config_from_dict(d)


# ---------------------------------------------------------------------------- defaults, files


def test_packaged_default_is_identical_to_configs_paper():
    assert PACKAGED.read_bytes() == PAPER.read_bytes()


def test_defaults_are_the_paper_case():
    paper = load_config(PAPER)
    assert Config() == paper
    assert config_from_dict({}) == paper
    assert load_config() == paper  # the packaged default
    assert tomllib.loads("") == {} and config_from_dict(tomllib.loads("")) == paper


def test_paper_values_as_interface_lists_them():
    c = load_config()
    assert (
        c.material.youngs_modulus,
        c.material.poisson_ratio,
        c.material.restitution,
        c.material.friction,
        c.material.density,
    ) == (5e6, 0.45, 0.9, 0.3, 2500.0)
    assert c.wall == dataclasses.replace(c.wall, restitution=0.9, friction=0.3, youngs_modulus=5e6, poisson_ratio=0.45)
    assert c.species == (Species("small", 0.002, 0.3), Species("large", 0.003, 0.7))
    assert (c.chute.length, c.chute.radius, c.chute.angle_deg, c.chute.insertion_z) == (1.3, 0.025, 30.0, 0.3)
    assert c.insertion == Insertion(2000, 0.1, (0.0, 0.0, 0.1), (-0.021, 0.021), (-0.010, 0.030), 0, "")
    assert c.run == Run(1e-5, 4.0, 1000, 0, "float32")
    assert (c.analysis.bin_width, c.analysis.smoothing) == (0.05, 0.01)


def test_small_config():
    c = load_config(SMALL)
    assert (
        c.chute.length,
        c.chute.insertion_z,
        c.insertion.n_particles,
        c.run.t_end,
        c.run.record_every,
        c.insertion.mass_rate,
    ) == (0.25, 0.05, 150, 0.5, 200, 0.1)
    paper = load_config(PAPER)
    assert (c.material, c.wall, c.species) == (paper.material, paper.wall, paper.species)
    assert (c.insertion.face_x, c.insertion.face_y) == (paper.insertion.face_x, paper.insertion.face_y)


@pytest.mark.parametrize("path, limit", [(PAPER, 0.3), (SMALL, 0.1)])
def test_insertion_face_can_carry_the_mass_rate(path, limit):
    c = load_config(path)
    (x0, x1), (y0, y1) = c.insertion.face_x, c.insertion.face_y
    solid_fraction = c.insertion.mass_rate / (c.material.density * c.insertion.velocity[2] * (x1 - x0) * (y1 - y0))
    assert solid_fraction < limit


def test_config_is_hashable_and_frozen():
    c = load_config()
    assert hash(c) == hash(load_config())
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.run.dt = 1.0


def test_types_are_normalised():
    c = config_from_dict({"insertion": {"velocity": [0, 0, 1], "mass_rate": 1}, "material": {"density": 2500}})
    assert c.insertion.velocity == (0.0, 0.0, 1.0) and isinstance(c.insertion.velocity, tuple)
    assert all(type(v) is float for v in c.insertion.velocity)
    assert type(c.insertion.mass_rate) is float and type(c.material.density) is float
    assert type(c.insertion.n_particles) is int


def test_wall_keys_default_to_material():
    c = config_from_dict({"material": {"friction": 0.5, "youngs_modulus": 1e7}})
    assert c.wall.friction == 0.5 and c.wall.youngs_modulus == 1e7
    c = config_from_dict({"material": {"friction": 0.5}, "wall": {"friction": 0.2}})
    assert c.wall.friction == 0.2 and c.material.friction == 0.5


# ---------------------------------------------------------------------------- round trip


@pytest.mark.parametrize(
    "cfg",
    [
        Config(),
        load_config(SMALL),
        load_config(
            overrides=[
                "run.precision=float64",
                "insertion.velocity=[0, 0, 0.2]",
                "species.0.diameter=0.0011",
                'species.0.name="tiny \\"one\\""',
                "wall.youngs_modulus=7e6",
                "material.friction=0",
                "run.dt=3e-6",
                "chute.angle_deg=12.345678901234567",
                "insertion.seed=4294967295",
                "analysis.large_species=large",
            ]
        ),
        config_from_dict({"species": [{"name": "only", "diameter": 0.002, "mass_fraction": 1.0}]}),
        config_from_dict(
            {
                "species": [
                    {"name": n, "diameter": d, "mass_fraction": f}
                    for n, d, f in [("a", 0.001, 0.1), ("b", 0.002, 0.2), ("c", 0.004, 0.7)]
                ]
            }
        ),
    ],
)
def test_toml_round_trip(cfg):
    text = config_to_toml(cfg)
    assert config_from_dict(tomllib.loads(text)) == cfg
    assert config_from_dict(config_to_dict(cfg)) == cfg


def test_toml_output_lists_every_key():
    normal = {"name": "n", "distribution": "normal", "diameter": 0.004, "sigma": 0.0002, "mass_fraction": 0.5}
    one = {"name": "one", "diameter": 0.002, "mass_fraction": 0.5}
    d = tomllib.loads(config_to_toml(config_from_dict({"species": [one, normal]})))
    for section, keys in SCHEMA.items():
        if section in ("collection", "periodic", "gravity", "outlet", "fill", "mesh_material", "mesh_motion"):
            # no experiment, periodic chute, own gravity, outlet, fill or meshes: left out, the case's text unchanged
            assert section not in d
            continue
        if section != "species":
            assert set(d[section]) == set(keys)
    # a species of one diameter lists its three keys, a distribution every key (bounds resolved)
    assert [set(t) for t in d["species"]] == [{"name", "diameter", "mass_fraction"}, set(SCHEMA["species"])]
    assert d["species"][1]["bounds"] == pytest.approx([0.004 - 3 * 0.0002, 0.004 + 3 * 0.0002], rel=1e-15)
    with_box = tomllib.loads(config_to_toml(replace(Config(), collection={"enabled": True})))
    assert set(with_box["collection"]) == set(SCHEMA["collection"])
    periodic = tomllib.loads(config_to_toml(replace(Config(), periodic={"enabled": True})))
    assert set(periodic["periodic"]) == set(SCHEMA["periodic"])
    vessel = tomllib.loads(config_to_toml(replace(Config(), gravity={"vector": [0.0, -9.81, 0.0]})))
    assert set(vessel["gravity"]) == set(SCHEMA["gravity"])
    fill = tomllib.loads(config_to_toml(replace(Config(), fill={"enabled": True, "n_particles": 10})))
    assert set(fill["fill"]) == set(SCHEMA["fill"])


# ---------------------------------------------------------------------------- overrides


def test_overrides():
    c = load_config(
        overrides=[
            'run.precision="float64"',
            "insertion.velocity=[0,0,0.2]",
            "insertion.n_particles=500",
            "chute.angle_deg=45",
            "material.restitution = 0.8",
            "species.large.diameter=0.004",
            "species.0.mass_fraction=0.4",
            "species.1.mass_fraction=0.6",
            "analysis.bin_width=0.1",
        ]
    )
    assert c.run.precision == "float64"
    assert c.insertion.velocity == (0.0, 0.0, 0.2)
    assert c.insertion.n_particles == 500
    assert c.chute.angle_deg == 45.0
    assert c.material.restitution == 0.8
    assert c.wall.restitution == 0.9  # paper.toml gives [wall] restitution explicitly
    assert c.species[1].diameter == 0.004
    assert [s.mass_fraction for s in c.species] == [0.4, 0.6]
    assert c.analysis.bin_width == 0.1


def test_bare_word_override_is_a_string():
    assert load_config(overrides=["run.precision=float64"]).run.precision == "float64"
    assert parse_override("species.0.name=tiny") == (["species", "0", "name"], "tiny")
    assert parse_override("run.dt=2e-5") == (["run", "dt"], 2e-5)
    assert parse_override("insertion.replay=") == (["insertion", "replay"], "")


def test_later_override_wins_and_file_is_untouched():
    raw = tomllib.loads(PAPER.read_text())
    out = apply_overrides(raw, ["run.dt=2e-5", "run.dt=3e-6"])
    assert out["run"]["dt"] == 3e-6 and raw["run"]["dt"] == 1e-5


def test_species_override_replaces_all():
    c = load_config(overrides=['species=[{name = "one", diameter = 0.002, mass_fraction = 1.0}]'])
    assert c.species == (Species("one", 0.002, 1.0),)


def test_overrides_apply_to_a_file(tmp_path):
    path = tmp_path / "case.toml"
    path.write_text("[run]\ndt = 2e-5\n[chute]\nangle_deg = 45\n")
    c = load_config(path, ["run.t_end=1"])
    assert (c.run.dt, c.run.t_end, c.chute.angle_deg, c.chute.length) == (2e-5, 1.0, 45.0, 1.3)
    assert load_config(str(path)) == load_config(path)


def test_replace_and_validate():
    c = replace(Config(), run={"dt": 2e-5}, chute={"angle_deg": 60})
    assert (c.run.dt, c.chute.angle_deg, c.run.t_end) == (2e-5, 60.0, 4.0)
    _raises(["run.dt", "0.001"], replace, Config(), run={"dt": 1e-3})
    bad = dataclasses.replace(Config(), run=dataclasses.replace(Config().run, dt=-1.0))
    _raises(["run.dt", "-1.0"], validate, bad)


def test_rayleigh_time_of_the_paper_case():
    # G = 5e6 / 2.9; t_R = pi * 1e-3 * sqrt(2500 / G) / (0.1631 * 0.45 + 0.8766)
    expected = math.pi * 1e-3 * math.sqrt(2500 / (5e6 / 2.9)) / (0.1631 * 0.45 + 0.8766)
    c = load_config()
    assert rayleigh_time(c) == pytest.approx(expected, rel=1e-12)
    assert rayleigh_time(c) == pytest.approx(1.2593e-4, rel=1e-4)
    assert rayleigh_time_of(1e-3, 5e6, 0.45, 2500.0) == rayleigh_time(c)
    assert c.run.dt <= DT_FRACTION * rayleigh_time(c)  # the paper's 1e-5 s passes (2.5e-5)


# ---------------------------------------------------------------------------- ConfigError cases


def test_config_error_is_a_value_error():
    assert issubclass(ConfigError, ValueError)


@pytest.mark.parametrize(
    "d, parts",
    [
        (
            {"material": {"youngs_modulus": 5e6, "colour": "red"}},
            ["unknown key", "material.colour", '"red"', "youngs_modulus", "density"],
        ),
        ({"run": {"dtt": 1e-5}}, ["run.dtt", "dt, t_end, record_every, snapshot_every, precision"]),
        (
            {"species": [{"name": "a", "diameter": 0.002, "mass_fraction": 1.0, "rho": 1}]},
            ["species.0.rho", "name, diameter, mass_fraction"],
        ),
        ({"materials": {}}, ["unknown section", "materials", "material, wall, species"]),
    ],
)
def test_unknown_key_or_section(d, parts):
    _raises(parts, config_from_dict, d)


@pytest.mark.parametrize(
    "section, key, value, shown",
    [
        ("material", "density", "2500", '"2500"'),
        ("material", "density", True, "true"),  # bools are never numbers
        ("insertion", "n_particles", 10.0, "10.0"),  # ints only
        ("insertion", "n_particles", True, "true"),
        ("insertion", "seed", 1.5, "1.5"),
        ("insertion", "velocity", [0, 0], "[0, 0]"),
        ("insertion", "velocity", [0, 0, "x"], '[0, 0, "x"]'),
        ("insertion", "face_x", 0.02, "0.02"),
        ("run", "precision", 64, "64"),
        ("run", "record_every", 1000.0, "1000.0"),
        ("chute", "length", [1.3], "[1.3]"),
    ],
)
def test_wrong_type(section, key, value, shown):
    msg = _raises([f"{section}.{key}", shown, "wrong type", "allowed"], _with, **{section: {key: value}})
    assert SCHEMA[section][key].kind.description in msg


def test_int_is_accepted_for_float():
    assert _with(chute={"length": 2}).chute.length == 2.0


@pytest.mark.parametrize(
    "section, key, value, allowed",
    [
        ("material", "youngs_modulus", 0, "youngs_modulus > 0"),
        ("material", "youngs_modulus", -5e6, "youngs_modulus > 0"),
        ("material", "poisson_ratio", 0.5, "0 <= poisson_ratio < 0.5"),
        ("material", "poisson_ratio", -0.1, "0 <= poisson_ratio < 0.5"),
        ("material", "restitution", 0, "0 < restitution <= 1"),
        ("material", "restitution", 1.1, "0 < restitution <= 1"),
        ("material", "friction", -0.1, "friction >= 0"),
        ("material", "density", 0, "density > 0"),
        ("wall", "restitution", 1.5, "0 < restitution <= 1"),
        ("wall", "friction", -1, "friction >= 0"),
        ("chute", "length", 0, "length > 0"),
        ("chute", "radius", -0.025, "radius > 0"),
        ("chute", "angle_deg", 91, "0 <= angle_deg <= 90"),
        ("chute", "insertion_z", 0, "insertion_z > 0"),
        ("insertion", "n_particles", 0, "n_particles >= 1"),
        ("insertion", "mass_rate", 0, "mass_rate > 0"),
        ("insertion", "seed", -1, "0 <= seed"),
        ("insertion", "face_x", [0.01, -0.01], "lo < hi"),
        ("insertion", "face_y", [0.0, 0.0], "lo < hi"),
        ("run", "dt", 0, "dt > 0"),
        ("run", "t_end", -1, "t_end > 0"),
        ("run", "record_every", 0, "record_every >= 1"),
        ("run", "snapshot_every", -1, "snapshot_every >= 0"),
        ("run", "precision", "float16", '"float32", "float64"'),
        ("analysis", "bin_width", 0, "bin_width > 0"),
        ("analysis", "smoothing", -0.01, "smoothing > 0"),
        ("optimise", "tangent_damping_mode", "mean", '"uniform", "fluctuation", "species_fluctuation"'),
        ("optimise", "tangent_damping_bin", -0.1, "tangent_damping_bin >= 0"),
    ],
)
def test_out_of_range(section, key, value, allowed):
    shown = repr(value).replace("'", '"')  # as TOML shows it: 0, 1.1, [0.0, 0.0], "x"
    _raises([f"{section}.{key} = {shown} is out of range; allowed: ", allowed], _with, **{section: {key: value}})


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_numbers(value):
    _raises(["chute.length", "not finite"], _with, chute={"length": value})
    _raises(["insertion.velocity", "not finite"], _with, insertion={"velocity": [0, 0, value]})


def test_species_errors():
    _raises(["species", "at least one"], config_from_dict, {"species": []})
    _raises(["species", "array of tables"], config_from_dict, {"species": {"name": "a"}})
    _raises(["species.0.mass_fraction", "missing"], config_from_dict, {"species": [{"name": "a", "diameter": 0.002}]})
    _raises(
        ["species.1.name", '"a"', "unique"],
        config_from_dict,
        {
            "species": [
                {"name": "a", "diameter": 0.002, "mass_fraction": 0.5},
                {"name": "a", "diameter": 0.003, "mass_fraction": 0.5},
            ]
        },
    )
    _raises(
        ["species.0.diameter", "-0.002", "diameter > 0"],
        config_from_dict,
        {"species": [{"name": "a", "diameter": -0.002, "mass_fraction": 1.0}]},
    )
    _raises(
        ["species.0.mass_fraction", "0 < mass_fraction <= 1"],
        config_from_dict,
        {
            "species": [
                {"name": "a", "diameter": 0.002, "mass_fraction": 0.0},
                {"name": "b", "diameter": 0.003, "mass_fraction": 1.0},
            ]
        },
    )
    _raises(
        ["species.0.name", "non-empty"],
        config_from_dict,
        {"species": [{"name": " ", "diameter": 0.002, "mass_fraction": 1.0}]},
    )


def test_mass_fractions_must_sum_to_one():
    msg = _raises(
        ["mass_fraction", "0.4", "0.7", "1.1", "sum", "1e-06"], load_config, overrides=["species.0.mass_fraction=0.4"]
    )
    assert "small" in msg and "large" in msg
    # within the tolerance is fine
    c = load_config(overrides=["species.0.mass_fraction=0.3000001"])
    assert c.species[0].mass_fraction == 0.3000001


def test_time_step_too_large_for_the_stiffness():
    t_r = rayleigh_time(Config())
    msg = _raises(
        ["run.dt", "0.0001", "t_R", f"{t_r:.4g}", "0.2", f"{0.2 * t_r:.4g}"], load_config, overrides=["run.dt=1e-4"]
    )
    assert "small" in msg
    load_config(overrides=[f"run.dt={0.2 * t_r * 0.999}"])  # just below the limit passes
    # a smaller species lowers the limit (t_R ~ r): 0.3 mm beads need dt < 3.8e-6 s
    _raises(["run.dt", "t_R"], load_config, overrides=["species.0.diameter=0.0003"])
    # and a stiffer material too (t_R ~ E^-1/2)
    _raises(["run.dt", "t_R"], load_config, overrides=["material.youngs_modulus=5e8"])


def test_chute_too_narrow():
    _raises(
        ["chute.radius", "0.002", "species.1.diameter", "0.003", "large", "< chute.radius"],
        load_config,
        overrides=["chute.radius=0.002"],
    )
    _raises(
        ["chute.radius", "0.025", "species.1.diameter", "0.03"], load_config, overrides=["species.large.diameter=0.03"]
    )


def test_insertion_z_inside_the_chute():
    _raises(["chute.insertion_z", "1.5", "chute.length", "1.3"], load_config, overrides=["chute.insertion_z=1.5"])


def test_insertion_face_inside_the_cross_section():
    _raises(
        ["insertion.face_x", "-0.03", "chute.radius", "0.025"],
        load_config,
        overrides=["insertion.face_x=[-0.03, 0.021]"],
    )
    _raises(["insertion.face_x", "0.026"], load_config, overrides=["insertion.face_x=[-0.021, 0.026]"])
    _raises(["insertion.face_y", "-0.03", "-chute.radius"], load_config, overrides=["insertion.face_y=[-0.03, 0.03]"])
    # narrowing the chute below the face is caught too
    _raises(["insertion.face_x", "0.02"], load_config, overrides=["chute.radius=0.02"])


def test_replay_file(tmp_path, monkeypatch):
    _raises(
        ["insertion.replay", "missing.csv", "no such file"],
        load_config,
        overrides=[f"insertion.replay={tmp_path / 'missing.csv'}"],
    )
    csv = tmp_path / "inflow.csv"
    csv.write_text("t_release_s,id,diameter_m,x_m,y_m\n")
    # relative to the config file's directory
    case = tmp_path / "case.toml"
    case.write_text('[insertion]\nreplay = "inflow.csv"\n')
    monkeypatch.chdir(ROOT)
    c = load_config(case)
    assert c.insertion.replay == str(csv)
    assert config_from_dict(tomllib.loads(config_to_toml(c))) == c
    # relative to the current directory on the command line
    monkeypatch.chdir(tmp_path)
    assert load_config(overrides=["insertion.replay=inflow.csv"]).insertion.replay == str(csv)
    # check_files=False lets a results file's config be read where the CSV is absent
    d = config_to_dict(c)
    d["insertion"]["replay"] = str(tmp_path / "gone.csv")
    assert config_from_dict(d, check_files=False).insertion.replay.endswith("gone.csv")


@pytest.mark.parametrize(
    "override, parts",
    [
        ("run.dt", ["run.dt", "section.key=value"]),
        ("=1", ["section.key=value"]),
        ("foo.bar=1", ["unknown section", "foo", "material, wall"]),
        ("run.dt.x=1", ["run.dt.x", "dt, t_end"]),
        ("run=5", ["run", "not a key"]),
        ("run.dt=[1,", ["run.dt", "not a valid TOML value"]),
        ('run.precision="float64', ["run.precision", "not a valid TOML value"]),
        ("run.dt=abc", ["run.dt", '"abc"', "wrong type", "a number"]),
        ("species.7.name=x", ["species", "7", "0 (small), 1 (large)"]),
        ("species.huge.diameter=0.004", ["huge", "0 (small), 1 (large)"]),
        ("species.0=1", ["species.N.KEY=value"]),
        ("species.0.colour=red", ["unknown key", "species.0.colour", "name, diameter, mass_fraction"]),
    ],
)
def test_bad_overrides(override, parts):
    _raises(parts, load_config, overrides=[override])


def test_file_errors(tmp_path):
    _raises(["nope.toml", "cannot read"], load_config, tmp_path / "nope.toml")
    _raises([str(tmp_path), "cannot read"], load_config, tmp_path)
    bad = tmp_path / "bad.toml"
    bad.write_text("[run\ndt = 1\n")
    _raises(["bad.toml", "not valid TOML"], load_config, bad)
    wrong = tmp_path / "wrong.toml"
    wrong.write_text("run = 5\n")
    _raises(["run = 5", "wrong type", "table [run]"], load_config, wrong)


def test_schema_is_read_from_the_dataclasses():
    """Each key is declared once, as a field: SCHEMA holds exactly the fields and their metadata."""
    import dataclasses as dc

    from jaxchute.config import Analysis, Material, Wall

    assert list(SCHEMA["material"]) == [f.name for f in dc.fields(Material)]
    assert list(SCHEMA["wall"]) == [f.name for f in dc.fields(Wall)]
    assert SCHEMA["analysis"]["bin_width"] is dc.fields(Analysis)[0].metadata["spec"]
    assert SCHEMA["run"]["dt"].unit == "s" and SCHEMA["chute"]["angle_deg"].unit == "deg"
    for section, keys in SCHEMA.items():
        assert keys, section


def test_large_species_defaults_to_the_last_and_must_name_a_species():
    from jaxchute.config import large_species_index, load_config

    cfg = config_from_dict({})
    assert cfg.analysis.large_species == "" and large_species_index(cfg) == 1
    small_is_large = config_from_dict({"analysis": {"large_species": "small"}})
    assert large_species_index(small_is_large) == 0
    with pytest.raises(ConfigError) as e:
        load_config(None, ["analysis.large_species=huge"])
    msg = str(e.value)
    assert "analysis.large_species" in msg and '"huge"' in msg and "'small'" in msg and "\n" not in msg


def test_step_counter_and_sideways_velocity_and_memory_are_refused():
    from jaxchute.config import MAX_STEPS, load_config
    from jaxchute.footprint import check_memory

    _raises(["run.t_end", "30000.0", "3e+09 steps", "2^31"], load_config, SMALL, overrides=["run.t_end=30000"])
    load_config(SMALL, overrides=["run.t_end=20000"])  # 2e9 steps: allowed
    _raises(
        ["run.record_every", str(MAX_STEPS), "run.record_every < 2^31"],
        load_config,
        overrides=[f"run.record_every={MAX_STEPS}"],
    )
    _raises(
        ["insertion.velocity", "0.01", "sideways", "[0, 0, vz]"],
        load_config,
        overrides=["insertion.velocity=[0.01, 0, 0.1]"],
    )
    cfg = load_config()
    check_memory(cfg, available=2**30)  # the paper case: a few MB
    for override, parts in [
        ("chute.length=1e6", ["chute.length = 1000000.0", "cells"]),
        ("insertion.n_particles=1000000000", ["insertion.n_particles = 1000000000"]),
        ("analysis.bin_width=1e-12", ["analysis.bin_width = 1e-12", "bins"]),
    ]:
        _raises(
            [*parts, "GiB of memory", "this machine has 1 GiB", "allowed:"],
            check_memory,
            load_config(overrides=[override]),
            available=2**30,
        )
