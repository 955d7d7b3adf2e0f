"""Triangle-mesh walls (jaxchute/mesh.py): STL reading and its errors, the nearest point of a
facet, LIGGGHTS 3.8's active edges and corners, one contact where a sphere touches a shared
edge, the history carried onto a coplanar facet, the candidate facets against a brute-force
search, a sphere on the study's mesh half-pipe against theory and the analytic wall, and
derivatives through mesh walls against central differences."""

import dataclasses
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxchute
from jaxchute import driver, mesh, validation, walls
from jaxchute.config import ConfigError, load_config
from jaxchute.insertion import Inflow
from jaxchute.model import build, case_inputs
from jaxchute.room import Capacities

jaxchute.configure()  # float64 for the physics and gradient checks

DATA = Path(__file__).parent / "data" / "meshes"
PIPE, END = DATA / "chute_pipe.stl", DATA / "chute_end.stl"  # LIGGGHTS's reference meshes (README there)


def square_and_ridge():
    """Two coplanar facets (a unit square in z = 0, split on its diagonal), and two facets
    folded along the line x = 0 (a ridge, 90 degrees): (T, 3, 3)."""
    square = np.array([[[0, 0, 0], [1, 0, 0], [1, 1, 0]], [[0, 0, 0], [1, 1, 0], [0, 1, 0]]], float)
    ridge = np.array([[[0, 0, 0], [0, 1, 0], [-1, 0, -1]], [[0, 0, 0], [1, 0, -1], [0, 1, 0]]], float)
    return square, ridge


def test_ascii_and_binary_stl_read_the_same(tmp_path):
    pipe = walls.HalfPipe(0.025, 0.1).triangles(16)
    mesh.write_stl(tmp_path / "a.stl", pipe, ascii=True)
    mesh.write_stl(tmp_path / "b.stl", pipe, ascii=False)
    a, b = mesh.read_stl(tmp_path / "a.stl"), mesh.read_stl(tmp_path / "b.stl")
    assert (tmp_path / "a.stl").read_bytes()[:5] == b"solid" and (tmp_path / "b.stl").read_bytes()[:5] != b"solid"
    np.testing.assert_allclose(a, pipe, rtol=0, atol=1e-7)  # ASCII keeps ~7 significant digits
    np.testing.assert_array_equal(b, pipe.astype(np.float32))  # binary STL is float32


def test_the_reference_meshes_load_with_their_provenance():
    m = mesh.load_meshes([PIPE, END])
    assert m.counts == (3328, 64) and m.n == 3392  # make_stl.py: 64 segments x 26 pieces x 2, a fan of 64
    lower, upper = m.bounds()
    np.testing.assert_allclose(lower, [-0.025, -0.025, 0.0], atol=1e-12)
    np.testing.assert_allclose(upper, [0.025, 0.0, 1.3], atol=1e-12)
    first = m.provenance()[0]
    assert first["n_triangles"] == 3328 and len(first["sha256"]) == 64


@pytest.mark.parametrize(
    "content, words",
    [
        (b"", "not an STL file"),
        (b"solid x\nendsolid x\n", "no facets"),
        (b"hello, this is not a mesh at all" * 3, "not an STL file"),
        (
            b"solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nvertex 2 0 0\nendloop\nendfacet\n"
            b"endsolid x\n",
            "degenerate",
        ),
        (
            b"solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nvertex nan 1 0\nendloop\nendfacet\n"
            b"endsolid x\n",
            "non-finite",
        ),
    ],
)
def test_bad_meshes_are_one_line_naming_the_key_and_file(tmp_path, content, words):
    path = tmp_path / "bad.stl"
    path.write_bytes(content)
    with pytest.raises(ConfigError) as error:
        mesh.read_stl(path)
    message = str(error.value)
    assert "\n" not in message and "chute.mesh" in message and "bad.stl" in message and words in message


def test_a_bad_mesh_on_the_command_line_exits_2_with_one_line(tmp_path):
    (tmp_path / "bad.stl").write_bytes(b"garbage" * 20)
    cmd = [sys.executable, "-m", "jaxchute", "run", "configs/small.toml", "--set", 'chute.walls="mesh"']
    cmd += ["--set", f'chute.mesh=["{tmp_path / "bad.stl"}"]', "--out", str(tmp_path / "x.h5")]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=Path(__file__).parents[1])
    assert done.returncode == 2, done.stderr
    lines = [line for line in done.stderr.strip().splitlines() if line]
    assert len(lines) == 1 and "chute.mesh" in lines[0] and "not an STL file" in lines[0]


def test_mesh_keys_are_checked_together(tmp_path):
    with pytest.raises(ConfigError, match=r"chute\.mesh = \[\]"):
        load_config("configs/small.toml", ['chute.walls="mesh"'])
    with pytest.raises(ConfigError, match='chute.walls = "half-pipe"'):
        load_config("configs/small.toml", [f'chute.mesh=["{PIPE}"]'])
    with pytest.raises(ConfigError, match="no such file"):
        load_config("configs/small.toml", ['chute.walls="mesh"', 'chute.mesh=["nowhere.stl"]'])


def test_an_insertion_face_that_cuts_a_mesh_is_refused():
    from jaxchute.model import build

    # the reference pipe with the face lowered into its floor (y from -0.030: below the bottom at -0.025)
    sets = ['chute.walls="mesh"', f'chute.mesh=["{PIPE}", "{END}"]', "insertion.face_y=[-0.030, 0.030]"]
    with pytest.raises(ConfigError, match="cuts the insertion face"):
        build(load_config(None, sets))


def test_nearest_point_is_the_nearest_of_a_dense_sampling():
    rng = np.random.default_rng(1)
    for _ in range(20):
        tri = rng.normal(size=(3, 3))
        p = rng.normal(size=(200, 3)) * 2
        q, feature = mesh.nearest(p, tri[0], tri[1] - tri[0], tri[2] - tri[0], xp=np)
        u, v = np.meshgrid(np.linspace(0, 1, 301), np.linspace(0, 1, 301))
        keep = u + v <= 1
        samples = tri[0] + u[keep, None] * (tri[1] - tri[0]) + v[keep, None] * (tri[2] - tri[0])
        brute = np.min(np.linalg.norm(p[:, None] - samples[None], axis=-1), axis=1)
        exact = np.linalg.norm(p - q, axis=1)
        # the sampling's spacing (1/300 of an edge, ~1e-2 here) bounds how far it can lie above the exact distance
        assert np.all(exact <= brute + 1e-12) and np.all(brute - exact < 2e-2)
        # a face point lies in the facet's plane over it; a corner point is a corner
        corner = feature >= 4
        np.testing.assert_allclose(q[corner], tri[feature[corner] - 4], atol=1e-12)


def test_active_edges_and_corners_follow_liggghts():
    square, ridge = square_and_ridge()
    both = np.concatenate([square, ridge + [5.0, 0, 0]])
    edges, corners = mesh.active_features(both, mesh.weld(both))
    # the square's diagonal (facet 0 edge 2: corner 2 -> 0, facet 1 edge 0) is shared by coplanar facets: on neither
    assert not edges[0, 2] and not edges[1, 0]
    assert edges[0, 0] and edges[0, 1] and edges[1, 1] and edges[1, 2]  # boundary edges
    # the ridge's shared edge (facet 2 edge 0, facet 3 edge 2) is active on the higher index only
    assert not edges[2, 0] and edges[3, 2]
    # a corner on the highest facet around it: the square's corner (0, 0, 0) on facet 1
    assert corners[1, 0] and not corners[0, 0]


def _contacts(triangles, position, radius, was_open=None):
    """(overlap, normal, carry) per facet of one sphere against `triangles`, every facet a candidate."""
    t = len(triangles)
    m = mesh.Mesh(triangles, mesh.weld(triangles), np.zeros(t, np.int32), ("t",), ("",), (t,), (), ())
    wall = mesh.MeshWall.of(m, reach=2 * radius)
    facets = jnp.arange(t, dtype=jnp.int32)[None]
    was_open = np.zeros((1, t), bool) if was_open is None else np.asarray([was_open])
    held = {"history": jnp.asarray(was_open[..., None] * [0.0, 1e-6, 0.0])}  # an open contact's state is not zero
    touch = mesh.contacts(
        wall, jnp.asarray([position], float), jnp.asarray([radius]), facets, held, jnp.ones(1, bool), t, t
    )
    assert int(touch.count) == t and np.all(np.asarray(touch.slot) == np.arange(t))  # one entry per facet, in order
    return np.asarray(touch.overlap), np.asarray(touch.normal), np.asarray(touch.carry)


def test_a_sphere_on_a_ridge_touches_it_once():
    _, ridge = square_and_ridge()
    # above the ridge line x = 0, y = 0.5, z = 0: both facets' nearest point is on the shared edge
    overlap, normal, _ = _contacts(ridge, [0.0, 0.5, 0.05], 0.1)
    assert (overlap > 0).sum() == 1 and overlap[1] == pytest.approx(0.05)
    np.testing.assert_allclose(normal[1], [0, 0, 1], atol=1e-12)


def test_a_sphere_over_the_flat_seam_touches_once_and_carries_its_history():
    square, _ = square_and_ridge()
    on_diagonal = [0.5, 0.5, 0.05]  # over the shared diagonal: two face contacts of coplanar facets
    overlap, _, _ = _contacts(square, on_diagonal, 0.1)
    assert (overlap > 0).sum() == 1 and overlap[0] == pytest.approx(0.05)  # the lower index, both new
    overlap, _, carry = _contacts(square, on_diagonal, 0.1, was_open=[False, True])
    assert (overlap > 0).tolist() == [False, True]  # the open contact stays, the new one beside it does not count
    # over facet 1 only, its contact new, facet 0's contact open last step: facet 1 takes facet 0's history
    overlap, _, carry = _contacts(square, [0.2, 0.7, 0.05], 0.1, was_open=[True, False])
    assert overlap[1] > 0 and carry[1] == 0


def test_candidates_are_every_facet_within_reach():
    """Also for the particles in the facet table's wide cells (around the end wall's fan centre,
    where 64 facets meet), and an overflow reported when they are more than their room."""
    m = mesh.load_meshes([PIPE, END])
    wall = mesh.MeshWall.of(m, reach=0.0025)
    cells = wall.cells
    assert len(cells.spill) > 1 and cells.table.shape[1] + cells.spill.shape[1] == 64  # some wide cells
    rng = np.random.default_rng(0)
    n, n_centre = 300, 20
    position = np.column_stack([rng.uniform(-0.03, 0.03, n), rng.uniform(-0.03, 0.01, n), rng.uniform(-0.01, 1.31, n)])
    position[:n_centre] = rng.uniform(-0.004, 0.004, (n_centre, 3))  # around the fan's centre
    radius = rng.uniform(0.001, 0.0015, n)
    skin = 0.0025 - 0.0015
    args = (wall, jnp.asarray(position), jnp.asarray(radius), skin)
    found, most, crowd = mesh.candidates(*args, room=64, spill_room=n)
    tri = m.triangles
    q, _ = mesh.nearest(
        position[:, None], tri[None, :, 0], tri[None, :, 1] - tri[None, :, 0], tri[None, :, 2] - tri[None, :, 0], xp=np
    )
    within = np.linalg.norm(position[:, None] - q, axis=-1) < (radius + skin)[:, None]
    expected = [np.flatnonzero(w) for w in within]
    assert int(most) == max(len(e) for e in expected) and int(most) <= 64
    for row, e in zip(np.asarray(found), expected):
        np.testing.assert_array_equal(row[row < m.n], e)
    # the particles in a wide cell, counted on the host from the table's own grid: some of those
    # near the fan's centre (a spill room of one less must then overflow)
    index = np.floor((position - cells.origin) / cells.cell).astype(int)
    inside = np.all((index >= 0) & (index < np.array(cells.shape)), axis=1)
    clipped = np.clip(index, 0, np.array(cells.shape) - 1)
    flat = np.where(inside, np.ravel_multi_index(tuple(clipped.T), cells.shape), -1)  # -1: the row outside
    in_wide = inside & (cells.wide[flat] < len(cells.spill) - 1)
    assert int(crowd) == int(in_wide.sum()) and int(crowd) > 1 and in_wide[n_centre:].sum() < int(crowd)
    short, _, overflowed = mesh.candidates(*args, room=64, spill_room=int(crowd) - 1)
    assert int(overflowed) == int(crowd)  # more than the room: the run grows it and reruns
    missed = [len(e) - int(np.sum(row < m.n)) for row, e in zip(np.asarray(short), expected)]
    assert max(missed) > 0 and min(missed) == 0


def _mesh_config(precision_config):
    return dataclasses.replace(
        precision_config, chute=dataclasses.replace(precision_config.chute, walls="mesh", mesh=(str(PIPE), str(END)))
    )


@pytest.mark.parametrize("friction, rolling", [(0.3, True), (0.05, False)])
def test_a_sphere_on_the_mesh_half_pipe_rolls_and_slides_as_on_the_analytic_one(monkeypatch, friction, rolling):
    """The study's mesh pipe's bottom is a shallow valley of two facets (1.4 degrees each
    way): a sphere rolling along it touches both, whose contact points turn its no-slip radius
    to R cos(1.4 deg) and its normal force to N / cos(1.4 deg); both move the acceleration by
    less than 2e-4 of itself against the analytic cylinder's straight bottom line."""
    analytic = validation.incline(30.0, friction=friction, t_end=0.05)
    monkeypatch.setattr(validation, "_config", lambda *a, **k: _mesh_config(_base_config(*a, **k)))
    on_mesh = validation.incline(30.0, friction=friction, t_end=0.05)
    theory = analytic["rolling"] if rolling else analytic["sliding"]
    assert on_mesh["acceleration"] == pytest.approx(theory, rel=1e-2)  # validation.py's tolerance against theory
    assert on_mesh["acceleration"] == pytest.approx(analytic["acceleration"], rel=1e-3)  # 5x the geometric 2e-4


_base_config = validation._config


def test_derivatives_through_mesh_walls_match_central_differences(tmp_path):
    """The small chute of tests/test_gradients.py as a mesh: d/d angle and d/d wall friction of
    the mean downstream velocity over a 200-step rollout, forward mode against central
    differences (h as there: 1e-4 degree, 1e-5), to 1e-4 (that test's tolerance)."""
    from jaxchute import gradients as gr
    from jaxchute.insertion import make_inflow
    from jaxchute.model import build
    from jaxchute.state import FLOWING

    length = 0.09
    mesh.write_stl(tmp_path / "pipe.stl", walls.HalfPipe(0.025, length).triangles(64), ascii=False)
    mesh.write_stl(tmp_path / "end.stl", walls.EndWall(0.025).triangles(64), ascii=False)
    sets = ['run.precision="float64"', "run.dt=2e-5", "run.t_end=0.12", "run.record_every=500"]
    sets += [f"chute.length={length}", 'insertion.mode="column"', 'chute.walls="mesh"']
    sets += [f'chute.mesh=["{tmp_path / "pipe.stl"}", "{tmp_path / "end.stl"}"]']
    config = load_config("configs/small.toml", sets)
    model = build(config)
    params = gr.params_of(config, 45.0)
    begin = gr.start(model, make_inflow(config, seed=0), params, 3000)
    state, nbrs = begin.state, begin.nbrs
    assert int(jnp.sum(state.status == FLOWING)) >= 50

    def scalars(final, particles):
        flowing = final.status == FLOWING
        return jnp.stack([jnp.sum(jnp.where(flowing, final.velocity[:, 2], 0.0)) / jnp.sum(flowing)])

    f = gr.scalar_of_run(model, begin, 200, scalars, checkpoint_every=20)
    value, forward = gr.value(f), gr.forward(f)
    for name, h in (("angle_deg", 1e-4), ("wall_friction", 1e-5)):
        i = gr.Params._fields.index(name)
        tangent = gr.Params(*(jnp.asarray(float(j == i)) for j in range(len(params))))
        _, d = forward(params, state, nbrs, tangent)
        shift = gr.Params(*(p + (h if j == i else 0.0) for j, p in enumerate(params)))
        back = gr.Params(*(p - (h if j == i else 0.0) for j, p in enumerate(params)))
        fd = (value(shift, state, nbrs) - value(back, state, nbrs)) / (2 * h)
        assert abs(float(d[0])) > 1e-6, name
        np.testing.assert_allclose(np.asarray(d), np.asarray(fd), rtol=1e-4, err_msg=name)


def test_jax_sees_the_mesh_as_constants():
    """The facet arrays enter a jitted step as constants of the program, not as arguments."""
    m = mesh.load_meshes([END])
    wall = mesh.MeshWall.of(m, reach=0.0025)
    f = jax.jit(lambda p: mesh.candidates(wall, p, jnp.full((1,), 0.001), 0.001, 8, 1)[1])
    assert int(f(jnp.asarray([[0.0, -0.01, 0.0005]]))) > 0


def _small_mesh_chute(tmp_path, length=0.25):
    mesh.write_stl(tmp_path / "pipe.stl", walls.HalfPipe(0.025, length).triangles(64), ascii=False)
    mesh.write_stl(tmp_path / "end.stl", walls.EndWall(0.025).triangles(64), ascii=False)
    return ['chute.walls="mesh"', f'chute.mesh=["{tmp_path / "pipe.stl"}", "{tmp_path / "end.stl"}"]']


def test_export_liggghts_writes_the_meshes_it_was_given(tmp_path):
    from jaxchute.liggghts import write_deck

    config = load_config("configs/small.toml", _small_mesh_chute(tmp_path))
    deck = write_deck(config, 30.0, 0, tmp_path / "deck").read_text()
    assert "fix mesh0_pipe all mesh/surface file mesh0_pipe.stl" in deck
    assert (
        "fix mesh1_end all mesh/surface file mesh1_end.stl" in deck and "n_meshes 2 meshes mesh0_pipe mesh1_end" in deck
    )
    assert (tmp_path / "deck" / "mesh0_pipe.stl").read_bytes() == (tmp_path / "pipe.stl").read_bytes()
    assert "chute_pipe.stl" not in deck


def test_export_liggghts_gives_a_mesh_of_its_own_material_a_type_of_its_own(tmp_path):
    from jaxchute.config import replace
    from jaxchute.liggghts import write_deck

    config = load_config("configs/small.toml", _small_mesh_chute(tmp_path))
    end = config.chute.mesh[1]
    config = replace(config, mesh_material=[{"file": end, "friction": 0.125, "restitution": 0.5}])
    deck = write_deck(config, 30.0, 0, tmp_path / "deck").read_text()
    # two species (types 1, 2), the walls (3: [wall], also the pipe's) and the end (4: its own)
    assert "create_box      4 domain" in deck
    assert "fix mesh0_pipe all mesh/surface file mesh0_pipe.stl type 3" in deck
    assert "fix mesh1_end all mesh/surface file mesh1_end.stl type 4" in deck
    rows = deck.split("coefficientFriction peratomtypepair 4 &\n")[1].split("\n")[:4]
    friction = [[float(v) for v in row.replace("&", "").split()] for row in rows]
    w, m = config.wall.friction, config.material.friction
    assert friction[0] == [m, m, w, 0.125] and [row[3] for row in friction] == [0.125] * 4
    assert "youngsModulus peratomtype" in deck and deck.count("0.125") == 7  # 4 + 3 of the symmetric matrix


def test_a_mesh_run_records_its_geometry(tmp_path):
    import h5py

    out = tmp_path / "r.h5"
    cmd = [sys.executable, "-m", "jaxchute", "run", "configs/small.toml", "--out", str(out)]
    for s in [*_small_mesh_chute(tmp_path), "run.t_end=0.02", "insertion.n_particles=30"]:
        cmd += ["--set", s]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=Path(__file__).parents[1])
    assert done.returncode == 0, done.stderr
    with h5py.File(out) as f:
        facts = [dict(f["runs/0000/mesh"][k].attrs) for k in sorted(f["runs/0000/mesh"])]
    assert [a["n_triangles"] for a in facts] == [len(walls.HalfPipe(0.025, 0.25).triangles(64)), 64]
    import hashlib

    assert facts[0]["sha256"] == hashlib.sha256((tmp_path / "pipe.stl").read_bytes()).hexdigest()
    np.testing.assert_allclose(facts[0]["upper"], [0.025, 0.0, 0.25], atol=1e-6)


def test_the_coplanar_rules_in_blocks_are_the_rules_entry_by_entry():
    """mesh._coplanar_rules against the rules written out for each pair of entries of one
    particle: random lists sorted by particle, each particle's entries within `block` places."""
    rng = np.random.default_rng(3)
    for block in (1, 3, 7):
        counts = rng.integers(1, block + 2, 40)  # up to block + 1 entries: within `block` places
        who = np.repeat(np.arange(len(counts)), counts)
        size = len(who) + 5
        who = np.concatenate([who, np.full(5, -1)])  # the list's unused end
        slot = np.concatenate(
            [np.concatenate([np.sort(rng.choice(20, c, replace=False)) for c in counts]), -np.ones(5, int)]
        )
        group, face, opened = rng.integers(0, 3, size), rng.random(size) < 0.6, rng.random(size) < 0.4
        held = who >= 0
        face, opened = face & held, opened & held
        dropped, carry = mesh._coplanar_rules(*(jnp.asarray(x) for x in (who, group, slot, face, opened)), block)
        want_dropped, want_carry = np.zeros(size, bool), np.full(size, -1)
        for e in range(size):
            for o in range(size):
                if o == e or who[e] < 0 or who[o] != who[e] or group[o] != group[e]:
                    continue
                want_dropped[e] |= face[e] & ~opened[e] & face[o] & (opened[o] | (o < e))
                if opened[o]:
                    want_carry[e] = max(want_carry[e], slot[o])
        np.testing.assert_array_equal(np.asarray(dropped), want_dropped)
        np.testing.assert_array_equal(np.asarray(carry), want_carry)


def test_the_remap_moves_each_facets_state_to_its_new_slot():
    t, k = 30, 6
    rng = np.random.default_rng(4)
    rows = [np.sort(rng.choice(t, rng.integers(0, k + 1), replace=False)) for _ in range(2 * 20)]
    pad = lambda r: np.concatenate([r, np.full(k - len(r), t)])  # noqa: E731
    old, new = np.stack([pad(r) for r in rows[::2]]), np.stack([pad(r) for r in rows[1::2]])
    history = rng.normal(size=(20, k, 3)) * (old < t)[..., None]  # padding slots carry zeros
    got = np.asarray(mesh.remap({"h": jnp.asarray(history)}, jnp.asarray(old), jnp.asarray(new))["h"])
    for n in range(20):
        for s in range(k):
            was = np.flatnonzero((old[n] == new[n, s]) & (new[n, s] < t))
            np.testing.assert_array_equal(got[n, s], history[n, was[0]] if len(was) else 0.0)


def test_a_chute_mesh_keeps_every_facet_a_sphere_touches_with_its_thinner_skin(tmp_path):
    """The chute's mesh takes a fraction of the list skin for its candidates; spheres walking
    onto the pipe's wall and along it, their facets found again whenever one has moved that
    skin (as step.step_parts does), hold every facet they touch at every step."""
    from jaxchute import chute, sizes
    from jaxchute.domain import list_reach

    config = load_config("configs/small.toml", _small_mesh_chute(tmp_path))
    _, wall = chute.chute_walls(config)
    radius = sizes.largest(config.species) / 2
    assert 0 < wall.skin == chute.FACET_SKIN_PER_SKIN * list_reach(config.species)[1] < list_reach(config.species)[1]
    assert wall.reach == pytest.approx(radius + wall.skin)
    rng = np.random.default_rng(5)
    n = 16
    angle = rng.uniform(-0.5 * np.pi, 0.5 * np.pi, n)  # below the axis, on the pipe's floor and sides
    start = 0.025 - radius - 2 * wall.skin
    position = np.column_stack([start * np.sin(angle), -start * np.cos(angle), rng.uniform(0.02, 0.2, n)])
    outward = np.column_stack([np.sin(angle), -np.cos(angle), np.zeros(n)])
    step = 0.15 * wall.skin * (outward / 8 + rng.normal(size=(n, 3)) / 2 + [0.0, 0.0, 1.0])  # m a step
    r = np.full(n, radius)
    search = jax.jit(lambda p: mesh.candidates(wall, p, jnp.asarray(r), wall.skin, 64, n)[0])
    tri = wall.mesh.triangles
    reference, found, touched = None, None, 0
    for _ in range(120):
        position = position + step
        if reference is None or mesh.needs_rebuild(position, reference, np.ones(n, bool), wall.skin):
            reference, found = position, np.asarray(search(jnp.asarray(position)))
        q, _ = mesh.nearest(
            position[:, None],
            tri[None, :, 0],
            tri[None, :, 1] - tri[None, :, 0],
            tri[None, :, 2] - tri[None, :, 0],
            xp=np,
        )
        touching = np.linalg.norm(position[:, None] - q, axis=-1) < radius
        touched += int(touching.sum())
        for row, facets in zip(found, touching):
            assert set(np.flatnonzero(facets)) <= set(row[row < wall.mesh.n].tolist())
    assert touched > n  # the spheres reached the wall


def test_particles_at_the_fans_centre_grow_their_room_and_the_run_is_the_same(tmp_path):
    """Beads released beside the end wall's centre, where the fan's 64 facets meet, sit in the
    facet table's wide cells, whose room (Capacities.facet_spill) a run grows on overflow and
    reruns, to the same bits as a run with room from the start."""
    config = load_config(
        "configs/small.toml", _small_mesh_chute(tmp_path) + ["insertion.n_particles=6", "run.t_end=0.02"]
    )
    x, y = np.meshgrid([-0.003, 0.0, 0.003], [-0.0015, 0.0015])
    position = np.column_stack([x.ravel(), y.ravel(), np.full(6, 0.0025)])  # 2 mm beads, 3 mm apart
    inflow = Inflow.at_once(np.zeros(6), np.full(6, 0.002), position, np.zeros((6, 3)))
    model = build(config)
    case = driver.Case(case_inputs(model, 30.0), inflow)
    roomy = dataclasses.replace(Capacities.initial(model), facet_spill=6)
    (plain,), _ = driver.run(model, [case], capacities=roomy)
    (grown,), capacities = driver.run(model, [case], capacities=dataclasses.replace(roomy, facet_spill=1))
    assert plain.n_overflows == 0 and grown.n_overflows > 0 and capacities.facet_spill > 1
    assert int(grown.state.step) == int(plain.state.step)
    for key in ("status", "position", "velocity", "spin", "facets"):
        np.testing.assert_array_equal(
            np.asarray(getattr(grown.state, key)), np.asarray(getattr(plain.state, key)), err_msg=key
        )
