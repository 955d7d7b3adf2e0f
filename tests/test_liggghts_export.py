"""jaxchute.liggghts: the exported LIGGGHTS deck, its meshes and the readers of its outputs.

The comparison with a real LIGGGHTS run (`test_liggghts_agrees_with_jaxchute`) runs only when
asked for: JAXCHUTE_LIGGGHTS=1 and `liggghts` on PATH (about a minute on 2 cores)."""

from __future__ import annotations

import math
import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from jaxchute.cli import main
from jaxchute.config import ConfigError, load_config, replace
from jaxchute.liggghts import (
    CASE,
    MESHES,
    liggghts_seeds,
    pipe_segments,
    read_exits,
    read_thermo,
    resting_overlap,
    write_deck,
    write_replay,
)
from jaxchute.walls import MIN_TRIANGLE_ANGLE, PIPE_PIECE, HalfPipe

ROOT = Path(__file__).resolve().parents[1]
SMALL = ROOT / "configs" / "small.toml"


def read_stl(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(triangles (n, 3, 3), normals (n, 3)) of an ASCII STL, parsed strictly."""
    text = path.read_text()
    assert text.startswith("solid ") and text.rstrip().splitlines()[-1].startswith("endsolid")
    facets = re.findall(
        r"facet normal (\S+) (\S+) (\S+)\s+outer loop\s+"
        r"vertex (\S+) (\S+) (\S+)\s+vertex (\S+) (\S+) (\S+)\s+vertex (\S+) (\S+) (\S+)\s+"
        r"endloop\s+endfacet",
        text,
    )
    assert len(facets) == text.count("endfacet") > 0
    values = np.array(facets, dtype=float)
    return values[:, 3:].reshape(-1, 3, 3), values[:, :3]


def deck_command(deck: str, name: str) -> list[str]:
    """The arguments of the (joined, &-continued) deck line starting with `name`."""
    text = deck.replace("&\n", " ")
    lines = [line.split() for line in text.splitlines() if line.startswith(name)]
    assert len(lines) == 1, name
    return lines[0]


@pytest.fixture(scope="module")
def small_deck(tmp_path_factory):
    cfg = load_config(SMALL)
    out = tmp_path_factory.mktemp("deck")
    return cfg, write_deck(cfg, 30.0, 0, out)


# ---------------------------------------------------------------------------- meshes


def test_deck_and_meshes_are_written(small_deck):
    cfg, deck = small_deck
    assert deck.name == "in.chute" and deck.is_file()
    for name in (CASE, *MESHES):
        assert (deck.parent / name).is_file()
    assert load_config(deck.parent / CASE) == replace(cfg, chute={"angle_deg": 30.0}, insertion={"seed": 0})
    assert "liggghts -in in.chute" in deck.read_text()


def test_half_pipe_mesh(small_deck):
    cfg, deck = small_deck
    rc, length = cfg.chute.radius, cfg.chute.length
    tris, normals = read_stl(deck.parent / "chute_pipe.stl")
    v = tris.reshape(-1, 3)
    assert np.allclose(np.hypot(v[:, 0], v[:, 1]), rc, rtol=0, atol=1e-14)
    assert v[:, 1].max() <= 0.0 and v[:, 1].min() == -rc
    assert (v[:, 0].min(), v[:, 0].max()) == (-rc, rc)
    assert (v[:, 2].min(), v[:, 2].max()) == (0.0, length)
    area = 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1).sum()
    assert area == pytest.approx(math.pi * rc * length, rel=1e-4)  # a half-cylinder, up to the sagitta
    centroid = tris.mean(axis=1)
    assert np.all(np.sum(normals[:, :2] * centroid[:, :2], axis=1) < 0)  # normals point to the axis
    # the facet count around: the sagitta stays below a bead's resting overlap; along z, LIGGGHTS's
    # mesh check passes (smallest angles: test_half_pipe_triangles)
    n = pipe_segments(cfg)
    assert smallest_angle(tris) >= MIN_TRIANGLE_ANGLE
    assert rc * (1 - math.cos(math.pi / (2 * n))) <= resting_overlap(cfg)
    assert 5e-7 < resting_overlap(cfg) < 2e-6  # Hertz under the weight of a 2 mm bead, E 5 MPa


def facets_around(tris: np.ndarray) -> int:
    """The flat facets a half-pipe mesh's triangles make: their distinct normals (to 1e-9)."""
    normals = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return len(np.unique(np.round(normals, 9), axis=0))


@pytest.mark.parametrize("segments", [None, 8, 64])
def test_deck_has_the_facet_count_asked_for(segments, tmp_path):
    """write_deck(segments=N): N flat facets around the half-pipe (default pipe_segments), the
    end wall and the exit face's half-disc in N triangles, and the deck's comment says N."""
    cfg = load_config(SMALL)
    deck = write_deck(cfg, 30.0, 0, tmp_path, segments=segments)
    n = pipe_segments(cfg) if segments is None else segments
    tris, _ = read_stl(tmp_path / "chute_pipe.stl")
    assert facets_around(tris) == n
    assert len(read_stl(tmp_path / "chute_end.stl")[0]) == n
    exit_face, _ = read_stl(tmp_path / "exitface.stl")
    assert np.sum(exit_face[:, :, 1].max(axis=1) <= 0.0) == n  # the half-disc's fan (the rest: the rectangle above)
    assert f"the half-pipe ({n} facets around" in deck.read_text()


@pytest.mark.parametrize("segments", [0, 7, -2, 2.0, True, 1026, 10**9])
def test_deck_refuses_a_bad_facet_count(segments, tmp_path):
    with pytest.raises(ConfigError, match=r"segments = .*allowed: an even integer from 2 to 1024"):
        write_deck(load_config(SMALL), 30.0, 0, tmp_path / "deck", segments=segments)
    assert not (tmp_path / "deck").exists()


def _chord(radius, segments):
    return 2 * radius * math.sin(math.pi / (2 * segments))


def smallest_angle(tris):
    """The smallest interior angle (deg) of triangles (n, 3, 3)."""
    angles = []
    for k in range(3):
        u, v = tris[:, (k + 1) % 3] - tris[:, k], tris[:, (k + 2) % 3] - tris[:, k]
        cos = np.sum(u * v, axis=1) / (np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1))
        angles.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    return float(np.min(angles))


@pytest.mark.parametrize(("radius", "length", "segments"), [(0.025, 1.3, 192), (0.025, 0.3, 64), (0.04, 0.07, 8)])
def test_half_pipe_triangles(radius, length, segments):
    """The half-pipe's mesh: no angle below MIN_TRIANGLE_ANGLE (LIGGGHTS 3.8 warns below 0.5 deg:
    'N elements have high aspect ratio'), no side along z longer than PIPE_PIECE, conforming
    (every edge is shared by two triangles, except those on the rims and the two ends: no vertex
    of one triangle in the middle of another's edge), and the facets' exact area."""
    tris = HalfPipe(radius, length).triangles(segments)
    assert smallest_angle(tris) >= MIN_TRIANGLE_ANGLE
    assert np.max(np.abs(np.diff(tris[:, :, 2], axis=1, append=tris[:, :1, 2]))) <= PIPE_PIECE + 1e-15
    edges = {}
    for t in np.round(tris / 1e-12).astype(np.int64):  # vertices are computed once each: exact keys
        for a, b in ((0, 1), (1, 2), (2, 0)):
            key = tuple(sorted((tuple(t[a]), tuple(t[b]))))
            edges[key] = edges.get(key, 0) + 1
    assert set(edges.values()) == {1, 2}
    for (p, q), count in edges.items():
        if count == 1:  # on a rim line (x = +-R, y = 0) or an end (z = 0 or L)
            p, q = np.array(p) * 1e-12, np.array(q) * 1e-12
            on_rim = p[1] == q[1] == 0 and abs(p[0]) == abs(q[0]) == pytest.approx(radius, abs=1e-12)
            on_end = p[2] == q[2] and (p[2] == 0 or p[2] == pytest.approx(length, abs=1e-12))
            assert on_rim or on_end
    area = 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1).sum()
    assert area == pytest.approx(segments * _chord(radius, segments) * length, rel=1e-12)  # flat strips


def test_end_wall_and_faces(small_deck):
    cfg, deck = small_deck
    rc, length, ins = cfg.chute.radius, cfg.chute.length, cfg.insertion
    end, _ = read_stl(deck.parent / "chute_end.stl")
    v = end.reshape(-1, 3)
    assert np.all(v[:, 2] == 0.0) and v[:, 1].max() <= 0.0
    assert np.hypot(v[:, 0], v[:, 1]).max() == pytest.approx(rc, abs=1e-14)
    area = 0.5 * np.linalg.norm(np.cross(end[:, 1] - end[:, 0], end[:, 2] - end[:, 0]), axis=1).sum()
    assert area == pytest.approx(math.pi * rc**2 / 2, rel=1e-4)
    face, normals = read_stl(deck.parent / "inface.stl")
    v = face.reshape(-1, 3)
    assert np.all(v[:, 2] == cfg.chute.insertion_z)
    assert (v[:, 0].min(), v[:, 0].max(), v[:, 1].min(), v[:, 1].max()) == (*ins.face_x, *ins.face_y)
    exit_face, normals = read_stl(deck.parent / "exitface.stl")
    v = exit_face.reshape(-1, 3)
    assert np.all(v[:, 2] == length) and np.allclose(normals, [0, 0, 1])  # planar, one side
    below = v[:, 1] < 0  # the chute's cross-section: the half-disc, and above the rim |x| <= Rc
    assert np.hypot(v[below, 0], v[below, 1]).max() == pytest.approx(rc, abs=1e-14)
    assert np.abs(v[:, 0]).max() == pytest.approx(rc, abs=1e-14)


# ---------------------------------------------------------------------------- deck values


def test_deck_carries_the_config(tmp_path):
    species = [
        {"name": "fine", "diameter": 0.0015, "mass_fraction": 0.2},
        {"name": "small", "diameter": 0.002, "mass_fraction": 0.3},
        {"name": "large", "diameter": 0.003, "mass_fraction": 0.5},
    ]
    cfg = replace(
        load_config(SMALL),
        species=species,
        run={"dt": 5e-6, "t_end": 0.7, "record_every": 400},
        insertion={"n_particles": 321, "mass_rate": 0.08, "velocity": [0.0, 0.0, 0.25]},
        wall={"restitution": 0.6, "friction": 0.5, "youngs_modulus": 7e6, "poisson_ratio": 0.3},
    )
    deck = write_deck(cfg, 45.0, 7, tmp_path).read_text()
    assert deck_command(deck, "timestep")[1] == "5e-06"
    assert deck_command(deck, "variable TMAX")[3] == "0.7"
    assert deck_command(deck, "create_box")[1] == "4"  # three species and the walls
    gravity = [float(x) for x in deck_command(deck, "fix gravi")[-3:]]
    assert gravity == pytest.approx([0.0, -math.cos(math.pi / 4), math.sin(math.pi / 4)], abs=1e-15)
    assert float(deck_command(deck, "fix gravi")[4]) == 9.81
    stream = deck_command(deck, "fix ins")
    assert stream[stream.index("nparticles") + 1] == "321"
    assert float(stream[stream.index("massrate") + 1]) == 0.08
    assert [float(x) for x in stream[stream.index("constant") + 1 :][:3]] == [0.0, 0.0, 0.25]
    assert deck_command(deck, "thermo ")[1] == "400"

    def table(name, n):
        words = deck_command(deck, f"fix {name}")
        return np.array(words[-n:], dtype=float)

    assert list(table("m1", 4)) == [5e6, 5e6, 5e6, 7e6]
    assert list(table("m2", 4)) == [0.45, 0.45, 0.45, 0.3]
    for name, particle, wall in (("m3", 0.9, 0.6), ("m4", 0.3, 0.5)):
        pairs = table(name, 16).reshape(4, 4)
        assert np.all(pairs[:3, :3] == particle) and np.all(pairs[:3, 3] == wall) and np.all(pairs[3, :3] == wall)
    for k, s in enumerate(species, 1):
        words = deck_command(deck, f"fix pts{k} ")
        assert words[words.index("atom_type") + 1] == str(k)
        assert float(words[-1]) == s["diameter"] / 2 and float(words[words.index("density") + 2]) == 2500.0
    distribution = deck_command(deck, "fix pdd")
    assert distribution[5] == "3" and [float(x) for x in distribution[7::2]] == [0.2, 0.3, 0.5]
    # the walls and faces are of the wall type
    assert {deck_command(deck, f"fix {m} ")[-1] for m in ("pipe", "endw", "inface", "exitface")} == {"4"}


@pytest.mark.parametrize("model", ["epsd2", "cdt"])
def test_deck_carries_rolling_resistance(tmp_path, model):
    cfg = replace(
        load_config(SMALL),
        material={"rolling_model": model, "rolling_friction": 0.05},
        wall={"rolling_friction": 0.2},
    )
    deck = write_deck(cfg, 30.0, 0, tmp_path).read_text()
    assert deck_command(deck, "pair_style")[-2:] == ["rolling_friction", model]
    walls = deck_command(deck, "fix walls")
    assert walls[walls.index("rolling_friction") + 1] == model and walls.index("rolling_friction") < walls.index("mesh")
    words = deck_command(deck, "fix m5")
    assert words[4] == "coefficientRollingFriction"
    pairs = np.array(words[-9:], dtype=float).reshape(3, 3)  # two species and the walls
    assert np.all(pairs[:2, :2] == 0.05) and np.all(pairs[:2, 2] == 0.2) and np.all(pairs[2, :2] == 0.2)
    plain = write_deck(load_config(SMALL), 30.0, 0, tmp_path / "plain").read_text()
    assert "rolling_friction" not in plain and "coefficientRollingFriction" not in plain


def test_deck_with_size_distributions(tmp_path):
    """A species with a distribution is SIZE_CLASSES templates of one atom type (LIGGGHTS 3.8's
    particletemplate/sphere has only `radius constant`), weighted by mass; the classes carry the
    species' mass and its particles per mass (the mean of d^-3 by mass), against theory."""
    from jaxchute.liggghts import SIZE_CLASSES

    species = [
        {"name": "small", "diameter": 0.002, "mass_fraction": 0.3},
        {"name": "n", "distribution": "normal", "diameter": 0.003, "sigma": 0.0003, "mass_fraction": 0.4},
        {"name": "ln", "distribution": "lognormal", "diameter": 0.0035, "sigma": 0.0004, "mass_fraction": 0.3},
    ]
    cfg = replace(load_config(SMALL), species=species, insertion={"face_x": [-0.019, 0.019]})
    deck = write_deck(cfg, 30.0, 0, tmp_path).read_text()
    assert deck_command(deck, "create_box")[1] == "4"  # one atom type per species, and the walls
    assert float(deck_command(deck, "fix pts1 ")[-1]) == 0.001  # one diameter: one template, as before
    assert "radius gaussian" not in deck and "radius lognormal" not in deck
    distribution = deck_command(deck, "fix pdd")
    names, weights = distribution[6::2], np.array(distribution[7::2], dtype=float)
    assert int(distribution[5]) == len(names) == 1 + 2 * SIZE_CLASSES
    assert weights.sum() == pytest.approx(1.0, abs=1e-12)
    Phi = lambda x: 0.5 * (1 + math.erf(x / math.sqrt(2)))
    for k, s in ((2, cfg.species[1]), (3, cfg.species[2])):
        lines = [deck_command(deck, f"fix pts{k}_{j} ") for j in range(1, SIZE_CLASSES + 1)]
        assert {w[w.index("atom_type") + 1] for w in lines} == {str(k)}
        d = np.array([2 * float(w[-1]) for w in lines])
        w = np.array([weights[names.index(f"pts{k}_{j}")] for j in range(1, SIZE_CLASSES + 1)])
        lo, hi = s.bounds
        edges = np.linspace(lo, hi, SIZE_CLASSES + 1)
        assert np.all((edges[:-1] < d) & (d < edges[1:]))  # each class's diameter within its class
        assert w.sum() == pytest.approx(s.mass_fraction, rel=1e-12)
        if s.distribution == "normal":  # the mass in each class: the truncated normal's
            z = (edges - 0.003) / 0.0003
            share = np.diff([Phi(x) for x in z]) / (Phi(3) - Phi(-3))
            np.testing.assert_allclose(w / s.mass_fraction, share, rtol=1e-10)
        else:  # particles per mass: E_mass[d^-3] of the truncated log-normal, in closed form
            s2 = math.log1p((0.0004 / 0.0035) ** 2)
            mu, sd = math.log(0.0035) - s2 / 2, math.sqrt(s2)
            a, b = (math.log(lo) - mu) / sd, (math.log(hi) - mu) / sd
            inverse_cube = math.exp(-3 * mu + 4.5 * s2) * (Phi(b + 3 * sd) - Phi(a + 3 * sd)) / (Phi(b) - Phi(a))
            assert np.sum(w / s.mass_fraction * d**-3.0) == pytest.approx(inverse_cube, rel=1e-10)
    # the smallest possible radius is the skin, as jaxchute's lists
    assert float(deck_command(deck, "neighbor ")[1]) == 0.001


def test_seeds_are_primes_derived_from_the_seed(tmp_path):
    seeds = liggghts_seeds(7, 6)
    assert len(set(seeds)) == 6 and all(p > 10000 for p in seeds)
    assert all(all(p % k for k in range(2, math.isqrt(p) + 1)) for p in seeds)
    assert liggghts_seeds(7, 6) == seeds and liggghts_seeds(8, 6) != seeds
    cfg = load_config(SMALL)
    a = write_deck(cfg, 30, 1, tmp_path / "a").read_text()
    assert write_deck(cfg, 30, 1, tmp_path / "b").read_text() == a
    assert write_deck(cfg, 30, 2, tmp_path / "c").read_text() != a


def test_what_insert_stream_cannot_do(tmp_path):
    cfg = load_config(SMALL)
    replay = tmp_path / "insert.csv"
    replay.write_text("t_release_s,id,diameter_m,x_m,y_m\n0.0,1,0.002,0.0,0.0\n")
    with pytest.raises(ConfigError, match="insertion.replay"):
        write_deck(replace(cfg, insertion={"replay": str(replay)}), 30, 0, tmp_path / "d")
    with pytest.raises(ConfigError, match="reaches into the half-pipe wall"):
        write_deck(replace(cfg, insertion={"face_x": [-0.024, 0.024], "face_y": [-0.02, 0.03]}), 30, 0, tmp_path / "d")


# ---------------------------------------------------------------------------- CLI


def test_cli_export(tmp_path, capsys):
    out = tmp_path / "deck"
    assert (
        main(
            [
                "export-liggghts",
                str(SMALL),
                "--angle",
                "45",
                "--seed",
                "3",
                "--set",
                "wall.friction=0.4",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    for name in ("in.chute", CASE, *MESHES):
        assert f"wrote {out / name}" in printed
    assert "liggghts -in in.chute" in printed
    cfg = load_config(out / CASE)
    assert (cfg.chute.angle_deg, cfg.insertion.seed, cfg.wall.friction, cfg.material.friction) == (45.0, 3, 0.4, 0.3)


def test_cli_export_pipe_segments(tmp_path, capsys):
    out = tmp_path / "deck"
    assert main(["export-liggghts", str(SMALL), "--pipe-segments", "24", "--out", str(out)]) == 0
    assert facets_around(read_stl(out / "chute_pipe.stl")[0]) == 24


@pytest.mark.parametrize(
    "args",
    [
        ["--set", "run.dt=1e-4"],
        ["--angle", "95"],
        ["--set", "insertion.face_y=[-0.02, 0.03]"],
        ["--pipe-segments", "5"],
        ["--pipe-segments", "0"],
    ],
)
def test_cli_export_errors(args, tmp_path, capsys):
    assert main(["export-liggghts", str(SMALL), *args, "--out", str(tmp_path / "deck")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("jaxchute: error: ") and err.count("\n") == 1
    assert not (tmp_path / "deck").exists()


def test_cli_export_out_is_a_file(tmp_path, capsys):
    (tmp_path / "deck").write_text("")
    assert main(["export-liggghts", "--out", str(tmp_path / "deck")]) == 2
    assert "is a file" in capsys.readouterr().err


# ---------------------------------------------------------------------------- readers, on made-up outputs


def test_read_thermo_keeps_repeated_steps_once(tmp_path):
    header = "Step Atoms time nins nexit mexit nchute nflow vx vy vz n1 vx1 vy1 vz1 n2 vx2 vy2 vz2"
    log = tmp_path / "log.liggghts"
    log.write_text(
        "\n".join(
            [
                header,
                "0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0",
                "INFO: Particle insertion ins: inserted 3 particle templates",
                "200 3 0.002 3 0 0 3 2 0.1 -0.2 0.3 2 0.1 -0.2 0.3 0 0 0 0",
                "Loop time of 0.1 on 1 procs for 200 steps with 3 atoms",
                "CHECK t=0.002",
                header,
                "200 3 0.002 3 0 0 3 2 0.1 -0.2 0.3 2 0.1 -0.2 0.3 0 0 0 0",
                "400 2 0.004 3 1 0.001 2 2 0.0 -0.1 0.5 1 0.0 -0.1 0.4 1 0.0 -0.1 0.6",
                "",
            ]
        )
    )
    th = read_thermo(log)
    assert list(th["step"]) == [0, 200, 400] and list(th["time"]) == [0.0, 0.002, 0.004]
    assert list(th["n_in_chute"]) == [0, 2, 2] and list(th["n_exited"]) == [0, 0, 1]
    assert th["velocity_mean_by_species"].shape == (3, 2, 3)
    assert np.isnan(th["velocity_mean_by_species"][1, 1]).all()
    assert th["velocity_mean_by_species"][2, 1] == pytest.approx([0.0, -0.1, 0.6])
    assert np.isnan(th["velocity_mean"][0]).all() and th["velocity_mean"][2, 2] == 0.5


def test_read_exits_interpolates_the_crossing(small_deck, tmp_path):
    cfg, deck = small_deck
    out = tmp_path / "run"
    shutil.copytree(deck.parent, out)
    length = cfg.chute.length
    (out / "exit_raw.txt").write_text(
        "# ID time  diameter x y z u v w  (ex ey ez, color)\n7  0.2142  0.003 0.001 -0.02 0.25 0.0 0.0 1.4\n"
    )
    frames = []
    for step, z in ((21300, length - 0.001), (21400, length + 0.0003)):
        frames.append(
            f"ITEM: TIMESTEP\n{step}\nITEM: NUMBER OF ATOMS\n1\nITEM: BOX BOUNDS ff ff ff\n"
            "-1 1\n-1 1\n-1 1\nITEM: ATOMS id type x y z vx vy vz\n"
            f"7 2 0.001 -0.02 {z!r} 0.0 0.0 1.3\n"
        )
    (out / "exit_dump.txt").write_text("".join(frames))
    e = read_exits(out)
    assert list(e["id"]) == [7] and list(e["species"]) == [1] and list(e["diameter"]) == [0.003]
    assert e["time"][0] == pytest.approx((21300 + 100 * 0.001 / 0.0013) * 1e-5, rel=1e-12)
    assert e["velocity"][0] == pytest.approx([0.0, 0.0, 1.3])


# ---------------------------------------------------------------------------- LIGGGHTS itself (opt-in)

needs_liggghts = pytest.mark.skipif(
    os.environ.get("JAXCHUTE_LIGGGHTS") != "1" or shutil.which("liggghts") is None,
    reason="set JAXCHUTE_LIGGGHTS=1 and put liggghts on PATH to run LIGGGHTS",
)


def _mean_se(x):
    return float(np.mean(x)), float(np.std(x, ddof=1) / math.sqrt(len(x)))


@pytest.mark.liggghts
@needs_liggghts
def test_liggghts_agrees_with_jaxchute(tmp_path):
    """configs/small.toml at 30 degrees (150 beads) through LIGGGHTS and, with LIGGGHTS's recorded
    inflow replayed, through jaxchute. Tolerances:
      * exited: rim losses are rare independent events (Poisson), so the two counts differ by a
        difference of Poisson counts, sd sqrt(lost_L + lost_J): allowed 3 sd (+1 so that zero
        losses on both sides still allow one);
      * mean exit time and mean exit v_z per species: the runs share the inflow but not the
        round-off, which chaos amplifies into independent exit orders: allowed 3 combined standard
        errors, plus for the times 2 dt (the replayed release is rounded to a step, the crossing
        is interpolated within one);
      * mean residence time from the n_in_chute series (int n dt / N): 3 combined standard errors
        of the per-particle residence times plus one sample interval (both series are sampled on
        the same steps, so the rectangle rule is off by less than one interval per particle).
    """
    from jaxchute.engine import simulate

    cfg = load_config(SMALL)
    deck = write_deck(cfg, 30.0, 0, tmp_path)
    proc = subprocess.run(
        ["liggghts", "-in", deck.name, "-echo", "none", "-nocite"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-2000:]
    assert "ERROR" not in proc.stdout
    assert "high aspect ratio" not in proc.stdout  # LIGGGHTS's mesh check (test_half_pipe_triangles)
    lig_exits, lig = read_exits(tmp_path), read_thermo(tmp_path / "log.liggghts")
    n = cfg.insertion.n_particles
    assert lig["n_inserted"][-1] == n and lig["n_in_chute"][-1] == 0  # finished before t_end
    assert lig["n_exited"][-1] == len(lig_exits["time"])

    # LIGGGHTS has emptied its chute within t_end (asserted above); jaxchute gets twice as long, so
    # that a slow tail (chaos: a bead still rolling at t_end, as in LIGGGHTS's own seed-to-seed
    # spread) does not end the comparison before every bead has left; all is compared on full sets
    horizon = replace(cfg, insertion={"replay": str(write_replay(tmp_path))}, run={"t_end": 2 * cfg.run.t_end})
    jax = simulate(horizon, angle_deg=30.0)
    assert jax.n_inserted == n and jax.extra_attrs["completed"]
    print(f"last exit: LIGGGHTS {np.max(lig_exits['time']):.4f} s, jaxchute {np.nanmax(jax.exit_time):.4f} s")
    lost_l, lost_j = n - len(lig_exits["time"]), jax.n_lost
    print(f"exited: LIGGGHTS {len(lig_exits['time'])}, jaxchute {jax.n_exited}")
    assert abs(len(lig_exits["time"]) - jax.n_exited) <= 3 * math.sqrt(lost_l + lost_j + 1)

    dt = cfg.run.dt
    for k, s in enumerate(cfg.species):
        for what, a, b, extra in (
            ("exit time", jax.exit_time[jax.exit_species == k], lig_exits["time"][lig_exits["species"] == k], 2 * dt),
            (
                "exit v_z",
                jax.exit_velocity[jax.exit_species == k, 2],
                lig_exits["velocity"][lig_exits["species"] == k, 2],
                0.0,
            ),
        ):
            (ma, sa), (mb, sb) = _mean_se(a), _mean_se(b)
            allowed = 3 * math.hypot(sa, sb) + extra
            print(
                f"{s.name} mean {what}: jaxchute {ma:.5f}, LIGGGHTS {mb:.5f}, diff {ma - mb:+.5f}, "
                f"allowed {allowed:.5f}"
            )
            assert abs(ma - mb) <= allowed

    interval = cfg.run.record_every * dt
    residence = jax.exit_time - jax.exit_release_time
    se = np.std(residence, ddof=1) / math.sqrt(len(residence))
    mean_j = np.sum(jax.series["n_in_chute"]) * interval / n
    mean_l = np.sum(lig["n_in_chute"]) * interval / n
    allowed = 3 * math.sqrt(2) * se + interval
    print(f"mean residence from the series: jaxchute {mean_j:.5f}, LIGGGHTS {mean_l:.5f}, allowed {allowed:.5f}")
    assert abs(mean_j - mean_l) <= allowed
    # LIGGGHTS's per-species velocity series: each released bead that exits travels
    # L - insertion_z downstream, one lost over the rim less; sampling adds < v_max * interval each
    travel = cfg.chute.length - cfg.chute.insertion_z
    for k in range(len(cfg.species)):
        distance = np.nansum(lig["n_by_species"][:, k] * lig["velocity_mean_by_species"][:, k, 2]) * interval
        exited = np.sum(lig_exits["species"] == k)
        slack = np.max(lig_exits["velocity"][:, 2]) * interval * (exited + lost_l)
        assert exited * travel - slack <= distance <= (exited + lost_l) * travel + slack
