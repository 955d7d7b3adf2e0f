"""One jaxchute case as a LIGGGHTS 3.8 deck, and readers for what the deck writes (numpy only).

    deck = write_deck(cfg, angle_deg=30, seed=0, out_dir="deck30")  # then: cd deck30 && liggghts -in in.chute
    exits = read_exits("deck30")                    # exit time, id, species, diameter, velocity
    series = read_thermo("deck30/log.liggghts")     # per-species mean velocities in the chute
    write_replay("deck30")                          # LIGGGHTS's inflow as a CSV for insertion.replay

The deck follows the study's LIGGGHTS deck (its origin: tests/data/README.md), every value
taken from the config: `pair_style gran model hertz tangential history`, mesh walls of the same
model, `fix insert/stream` through the insertion face (with [fill]: `fix insert/pack` of the
fill's region once, then a settle until at rest, as jaxchute's), `fix massflow/mesh` on the exit face.
Species k (0-based) is atom type k+1; the walls have their own type, n_species+1, so that the
particle-wall restitution and friction (LIGGGHTS takes them from the per-type-pair tables at
(particle type, wall type)) and the wall's Young's modulus and Poisson ratio are [wall]'s.

A species with a size distribution is exported as SIZE_CLASSES templates of type k+1, one per
size class (sizes.size_classes), in `particledistribution/discrete` by mass: LIGGGHTS 3.8's
`particletemplate/sphere` accepts only `radius constant` (fix_template_sphere.cpp refuses any
other style; its manual: "any kind of distribution can be approximated" by several templates).
"""

from __future__ import annotations

import dataclasses
import math
import shutil
from pathlib import Path

import numpy as np

from jaxchute import sizes
from jaxchute.config import Config, ConfigError, config_to_toml, load_config, replace
from jaxchute.insertion import stream_packets

__all__ = [
    "write_deck",
    "read_exits",
    "read_thermo",
    "read_final",
    "read_inflow",
    "write_replay",
    "liggghts_seeds",
    "pipe_segments",
    "resting_overlap",
    "DECK",
    "CASE",
    "MESHES",
]

DECK = "in.chute"
CASE = "jaxchute.toml"  # the resolved config of the deck (with its angle and seed)
MESHES = ("chute_pipe.stl", "chute_end.stl", "inface.stl", "exitface.stl")
GRAVITY = 9.81  # m/s^2, as jaxchute.chute.GRAVITY
CHUNK_STEPS = 5000  # steps per `run` between the deck's stop checks (the reference's)
EXIT_WINDOW = 0.03  # m, the exit dump records particles within this distance of z = L
EXIT_DUMP_EVERY = 100  # steps between exit-window records (fewer if the window needs it)
DOMAIN_MARGIN = 0.015  # m, around the pipe in x and y, and behind the insertion volume
DOMAIN_TOP = 0.03  # m above the insertion face (and above jaxchute's grid top)
WALL_MESHES = ("chute_pipe", "chute_end")  # the STL of each of chute.walls(), in order
SIZE_CLASSES = 12  # templates per species with a size distribution (0.5 sigma wide for a normal's 6 sigma)


def templates_of(config: Config) -> list[tuple[int, float, float]]:
    """The deck's particle templates: (species index, diameter m, mass fraction of the whole
    inflow) each, species in order, a species of one diameter one template."""
    out = []
    for k, s in enumerate(config.species):
        diameters, shares = sizes.size_classes(s, SIZE_CLASSES)
        out += [(k, float(d), s.mass_fraction * float(w)) for d, w in zip(diameters, shares)]
    return out


SNAPSHOT_DUMP = "all_dump.txt"  # with moving meshes or run.snapshot_every: every particle, every so many steps
FINAL_DUMP = "final_dump.txt"  # with the collection box: every bead's place at the end


# --------------------------------------------------------------------------------------------
# Seeds and mesh resolution.
# --------------------------------------------------------------------------------------------


def _is_prime(n: int) -> bool:
    if n < 2 or n % 2 == 0:
        return n == 2
    return all(n % k for k in range(3, math.isqrt(n) + 1, 2))


def liggghts_seeds(seed: int, n: int) -> list[int]:
    """n distinct primes in (1e7, 1e8) derived from `seed` (LIGGGHTS wants primes > 10000)."""
    rng = np.random.default_rng(seed)
    primes: list[int] = []
    while len(primes) < n:
        p = int(rng.integers(10_000_000, 99_000_000))
        while not _is_prime(p):
            p += 1
        if p not in primes:
            primes.append(p)
    return primes


def resting_overlap(config: Config) -> float:
    """Hertz overlap (m) of the smallest particle resting on the wall under its own weight."""
    m, w = config.material, config.wall
    r = sizes.smallest(config.species) / 2
    youngs = 1.0 / ((1 - m.poisson_ratio**2) / m.youngs_modulus + (1 - w.poisson_ratio**2) / w.youngs_modulus)
    weight = m.density * 4 / 3 * math.pi * r**3 * GRAVITY
    return (3 * weight / (4 * youngs * math.sqrt(r))) ** (2 / 3)


def pipe_segments(config: Config) -> int:
    """Facets around the half-pipe's semicircle (even, so that a vertex lies at the bottom).

    A facet spanning dphi = pi/n lies inside the circle by at most its sagitta
    Rc (1 - cos(dphi/2)). The smallest overlap scale of the flow is a small bead resting on the
    wall under its own weight (resting_overlap: 0.85 um for the paper's beads; the weight of the
    layers above and impacts at 0.5 m/s give a few um to 60 um). With the sagitta below it, a bead
    moving across facets sees its contact's overlap change by less than the overlap itself (the
    facets along z are exact: the cylinder is straight). Paper case: n = 192, sagitta 0.84 um,
    facets 0.41 mm wide (pi Rc / n); the reference deck's 64 facets have a sagitta of 7.5 um, 9 resting
    overlaps. The finer mesh costs LIGGGHTS about 2.2x the time of the 64-facet one (measured on
    configs/small.toml and on the first 0.25 s of the paper case, where most beads touch the wall).
    More facets are not closer to an exact cylinder in LIGGGHTS: a bead reaching across an edge
    between two facets gets a contact with each (adjacent facets are not coplanar to LIGGGHTS), and
    the more facets, the more often (experiments/studies/dense_facets.py; export-liggghts --pipe-segments).
    """
    sagitta = resting_overlap(config)
    half_angle = math.acos(max(1.0 - sagitta / config.chute.radius, -1.0))
    n = math.ceil(math.pi / (2 * half_angle))
    return n + n % 2


# --------------------------------------------------------------------------------------------
# STL meshes (frame of physics.md: x cross-stream, y up from the floor, z downstream).
# --------------------------------------------------------------------------------------------


def _write_stl(path: Path, name: str, triangles: np.ndarray) -> int:
    """An ASCII STL of triangles (n, 3, 3) (m); normals from the winding. Returns n."""
    normals = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    lines = [f"solid {name}"]
    for n, tri in zip(normals, triangles):
        lines += [f"  facet normal {n[0]:.12e} {n[1]:.12e} {n[2]:.12e}", "    outer loop"]
        lines += [f"      vertex {v[0]:.12e} {v[1]:.12e} {v[2]:.12e}" for v in tri]
        lines += ["    endloop", "  endfacet"]
    lines.append(f"endsolid {name}")
    path.write_text("\n".join(lines) + "\n", encoding="ascii")
    return len(triangles)


def _rectangle(z: float, xr, yr) -> np.ndarray:
    """Two triangles of the rectangle xr x yr in the plane z (normal +z)."""
    a, b, c, d = (xr[0], yr[0], z), (xr[1], yr[0], z), (xr[1], yr[1], z), (xr[0], yr[1], z)
    return np.array([(a, b, c), (a, c, d)], dtype=float)


# --------------------------------------------------------------------------------------------
# The deck.
# --------------------------------------------------------------------------------------------


def _g(x: float) -> str:
    return repr(float(x))


def _check_exportable(cfg: Config, extrude: float) -> None:
    """What insert/stream cannot do as jaxchute's inflow does: raise ConfigError."""
    ins, rc = cfg.insertion, cfg.chute.radius
    r_max = sizes.largest(cfg.species) / 2
    if cfg.periodic.enabled:
        raise ConfigError(
            "periodic.enabled = true: export-liggghts writes a chute deck; allowed: export-lammps for a periodic chute"
        )
    if cfg.chute.walls == "mesh":
        rc = math.inf  # the meshes' own insertion check (mesh.check_face) holds
    if cfg.gravity.vector:
        gravity_angle(cfg)  # a chute's gravity at some angle, or refused
    if cfg.outlet.normal:
        raise ConfigError(
            f"outlet.normal = {list(cfg.outlet.normal)}: export-liggghts writes the chute's exit z = chute.length "
            "only; allowed: outlet.point = [] and outlet.normal = [] for export-liggghts"
        )
    if ins.replay:
        raise ConfigError(
            f"insertion.replay = {ins.replay!r}: the deck inserts with LIGGGHTS's "
            f'insert/stream; allowed: "" for export-liggghts'
        )
    if cfg.fill.enabled:
        return  # insert/pack fills the region instead: the face's checks do not apply
    # insert/stream places centres anywhere on the face (jaxchute keeps spheres inside the pipe)
    x_far = max(abs(ins.face_x[0]), abs(ins.face_x[1]))
    if ins.face_y[0] < 0 and math.hypot(x_far, ins.face_y[0]) + r_max > rc:
        raise ConfigError(
            f"insertion.face_x = {list(ins.face_x)}, insertion.face_y = {list(ins.face_y)}: "
            f"a sphere of radius {r_max} m centred at a lower corner reaches into the "
            f"half-pipe wall (radius {rc} m), where LIGGGHTS's insert/stream would put it; "
            f"allowed: hypot(corner) + largest radius <= chute.radius"
        )
    if cfg.chute.insertion_z - extrude - 2 * r_max < 0:
        raise ConfigError(
            f"chute.insertion_z = {cfg.chute.insertion_z} m: LIGGGHTS's insertion volume "
            f"({extrude} m deep behind the face) reaches the end wall; allowed: "
            f"insertion_z >= {extrude + 2 * r_max:.4g} m"
        )


def gravity_angle(cfg: Config) -> float:
    """The chute angle (deg) whose gravity g (0, -cos, sin), g = 9.81 m/s^2, is gravity.vector
    (a drum's (0, -g, 0) is 0 degrees, a hopper's (0, 0, g) along its axis z is 90); ConfigError
    for another vector (the deck's gravity is the chute's)."""
    gx, gy, gz = cfg.gravity.vector
    if gx != 0.0 or abs(math.sqrt(gx * gx + gy * gy + gz * gz) - GRAVITY) > 1e-9 * GRAVITY or gy > 0 or gz < 0:
        raise ConfigError(
            f"gravity.vector = {list(cfg.gravity.vector)}: export-liggghts writes gravity as the chute's, "
            f"{GRAVITY} (0, -cos a, sin a) for an angle a in [0, 90] degrees; allowed: such a vector, or []"
        )
    return math.degrees(math.atan2(gz, -gy))


def mesh_moves(cfg: Config, names) -> tuple[list[str], list[tuple[float, str]]]:
    """(commands, removals) of the meshes' [[mesh_motion]]: a move/mesh per motion, defined
    before the walls' fix (LIGGGHTS 3.8 crashes on a move/mesh defined after a run), turning at
    a variable omega (rad/s) and moving at variable velocities that are zero before `start`
    (rotate/variable about the axis, its sign the turn's way; linear/variable); and the (time s,
    mesh name) of each removal, in time order. With [fill], `start` counts from the settle's
    end (the deck's variables `filled`, 0 while it settles, and `tfill`, its end in s), as
    jaxchute's run proper starts at t = 0 from the settled fill."""
    by_file = {m.file: m for m in cfg.mesh_motion}
    commands, removals = [], []
    for name, source in zip(names, cfg.chute.mesh):
        m = by_file.get(source)
        if m is None:
            continue
        going = f"v_filled*(step*dt-v_tfill>={_g(m.start)})" if cfg.fill.enabled else f"(step*dt>={_g(m.start)})"
        if m.rpm != 0.0:
            commands.append(f"variable omega_{name} equal {going}*{_g(2 * math.pi * m.rpm / 60.0)}")
            commands.append(
                f"fix rot_{name} all move/mesh mesh {name} rotate/variable origin {' '.join(_g(c) for c in m.point)} "
                f"axis {' '.join(_g(c) for c in m.axis)} omega v_omega_{name}"
            )
        if any(v != 0.0 for v in m.velocity):
            for a, v in zip("xyz", m.velocity):
                commands.append(f"variable v{a}_{name} equal {going}*{_g(v)}")
            commands.append(
                f"fix lin_{name} all move/mesh mesh {name} linear/variable v_vx_{name} v_vy_{name} v_vz_{name}"
            )
        if m.remove_at > 0:
            removals.append((m.remove_at, name))
    return commands, sorted(removals)


def _fill_region(fill) -> str:
    """LIGGGHTS's region fillR of a [fill] (box, or cylinder along x, y or z)."""
    if fill.region == "box":
        bounds = " ".join(f"{_g(lo)} {_g(hi)}" for lo, hi in zip(fill.lower, fill.upper))
        return f"region fillR block {bounds} units box"
    a = "xyz".index(fill.axis)
    across = " ".join(_g(fill.centre[k]) for k in range(3) if k != a)
    ends = f"{_g(fill.centre[a] - fill.length / 2)} {_g(fill.centre[a] + fill.length / 2)}"
    return f"region fillR cylinder {fill.axis} {across} {_g(fill.radius)} {ends} units box"


def _fill_sections(cfg: Config, seed: int) -> dict[str, str]:
    """The deck's text of a [fill], as jaxchute's (packing.py, filling.py): `clock` (the
    variables `filled`, 0 until the settle ends, and `tfill`, its end in s: the run proper's
    times and the meshes' starts count from it), `insert` (insert/pack of the mixture, once, at
    rest, wholly inside the region: fill.solid_fraction as volumefraction_region, or
    fill.n_particles as particles_in_region), `settle` (runs of jaxchute's chunk length until
    the mean kinetic energy per particle, thermo's ke with norm yes, is below fill.settle_ke, or
    for fill.settle_max_time), `setup` (a run of 0 steps: the run proper's dumps set up) and
    `doc` (the deck's header lines on it)."""
    from jaxchute.model import STEPS_PER_CHUNK

    f, dt = cfg.fill, cfg.run.dt
    check = cfg.run.record_every * max(1, round(STEPS_PER_CHUNK / cfg.run.record_every))
    settle_steps = math.ceil(f.settle_max_time / dt - 1e-9)
    target = (
        f"particles_in_region {f.n_particles}" if f.n_particles > 0 else f"volumefraction_region {_g(f.solid_fraction)}"
    )
    return {
        "clock": "variable filled equal 0  # 1 once the fill has settled\nvariable tfill equal 0.0  # s, its end\n",
        "insert": f"""\
# the fill ([fill]): the mixture placed at random without overlap, at rest, wholly inside the
# {f.region} fillR, at the first step
{_fill_region(f)}
fix ins all insert/pack seed {seed} distributiontemplate pdd insert_every once overlapcheck yes all_in yes &
    vel constant 0.0 0.0 0.0 region fillR {target}
""",
        "settle": f"""\
# ---- the settle: runs of {check} steps until the mean kinetic energy per particle is below
# fill.settle_ke = {_g(f.settle_ke)} J, or for fill.settle_max_time = {_g(f.settle_max_time)} s ({settle_steps} steps)
thermo_style    custom step atoms ke
thermo_modify   lost ignore norm yes
thermo          {check}
variable keatom equal ke
variable settleleft equal {settle_steps}-step
variable nsettle equal v_settleleft+({check}<v_settleleft)*({check}-v_settleleft)
variable settled equal (v_keatom<{_g(f.settle_ke)})||(step>={settle_steps})
label settleloop
run ${{nsettle}} pre no post no
if "${{settled}} == 1" then "jump SELF settleend"
jump SELF settleloop
label settleend
variable stepnow equal step
variable nfill equal ${{stepnow}}
variable tfill equal ${{nfill}}*{_g(dt)}
variable filled equal 1
print "SETTLED t=${{tfill}} steps=${{nfill}} atoms=${{nins}} ke=${{keatom}}"

""",
        "setup": "run 0 post no\n\n",
        "doc": (
            "# [fill]: insert/pack fills the region fillR, then the settle; the run proper starts at its end\n"
            "# (thermo's time, TMAX and the meshes' starts count from it; the dumps' steps from the settle's start;\n"
            "# the log's SETTLED line gives its steps). No insert/stream, so no ins_dump.txt.\n"
        ),
    }


MAX_PIPE_SEGMENTS = 1024  # the meshes' triangles grow as its square: 2048 on the paper case, 378 MB in 44 s


def check_segments(segments, name="segments =") -> int:
    """An explicit facet count: an even integer from 2 (a vertex at the pipe's bottom) to
    MAX_PIPE_SEGMENTS, else ConfigError naming `name` (e.g. "--pipe-segments")."""
    if (
        isinstance(segments, bool)
        or not isinstance(segments, (int, np.integer))
        or not 2 <= segments <= MAX_PIPE_SEGMENTS
        or segments % 2
    ):
        raise ConfigError(
            f"{name} {segments!r}: facets around the half-pipe; allowed: an even integer from 2 to "
            f"{MAX_PIPE_SEGMENTS} (the deck's meshes grow as its square: 2048 on the paper case, 378 MB)"
        )
    return int(segments)


def _species_doc(k: int, s, n_templates: int) -> str:
    """The deck's comment line on atom type k+1."""
    if s.distribution == "constant":
        return f"#   type {k + 1}: species {k} {s.name!r}, diameter {s.diameter} m, mass fraction {s.mass_fraction}"
    spread = "" if s.distribution == "uniform" else f", sigma {s.sigma} m"
    return (
        f"#   type {k + 1}: species {k} {s.name!r}, {s.distribution} by mass, diameter {s.diameter} m{spread}, "
        f"bounds {list(s.bounds)} m, mass fraction {s.mass_fraction}: {n_templates} size classes, "
        f"templates pts{k + 1}_*\n#     (particletemplate/sphere has only 'radius constant' in LIGGGHTS 3.8)"
    )


def write_deck(config: Config, angle_deg: float, seed: int, out_dir, segments: int | None = None) -> Path:
    """Write the LIGGGHTS deck of `config` at `angle_deg` with seeds derived from `seed` into
    out_dir (created): in.chute, the STL meshes and jaxchute.toml (the resolved case). `segments`:
    facets around the half-pipe's semicircle (and the end wall's and exit face's half-discs),
    an even number >= 2; default pipe_segments(config). Returns the path of in.chute; run it with
    `liggghts -in in.chute` from out_dir."""
    if config.gravity.vector:  # a vessel's gravity, written as the chute's at its angle
        angle_deg = gravity_angle(config)
    cfg = replace(config, chute={"angle_deg": float(angle_deg)}, insertion={"seed": int(seed)})
    out = Path(out_dir)
    ch, ins, run, m, w = cfg.chute, cfg.insertion, cfg.run, cfg.material, cfg.wall
    n_species = len(cfg.species)
    wall_type = n_species + 1
    box_type = n_species + 2  # the collection box's walls, where there is one
    r_min = sizes.smallest(cfg.species) / 2
    r_max = sizes.largest(cfg.species) / 2
    templates = templates_of(cfg)
    # packets every insert_every steps, each extrude deep (insertion.extrude_length): as the
    # stream mode of jaxchute's own inflow (insertion.stream_packets)
    insert_every, extrude = stream_packets(cfg)
    _check_exportable(cfg, extrude)
    rc, length = ch.radius, ch.length
    user_meshes = ch.mesh if ch.walls == "mesh" else ()
    if user_meshes:  # the domain around the meshes: their bounds stand for the half-pipe's radius
        from jaxchute.mesh import load_meshes

        lower, upper = load_meshes(user_meshes).bounds()
        rc = float(max(np.max(np.abs(lower[:2])), np.max(np.abs(upper[:2]))))
    # an upper bound of any speed: free fall over the chute from the inflow speed
    v_max = math.sqrt(float(np.dot(ins.velocity, ins.velocity)) + 2 * GRAVITY * length)
    window = EXIT_WINDOW
    if user_meshes and upper[2] < length:  # a vessel's outlet below its meshes: the window ends at them
        window = min(EXIT_WINDOW, length - float(upper[2]))
    exit_every = max(1, min(EXIT_DUMP_EVERY, math.floor(window / (v_max * run.dt))))
    top = max(ins.face_y[1], 0.0) + DOMAIN_TOP
    # the box: the reference's (4 cm wide, 3 cm above the face); past the exit it holds the exit
    # window, so that every crossing has a record on both sides (v_max * exit_every * dt <= window)
    lo = (-rc - DOMAIN_MARGIN, -rc - DOMAIN_MARGIN, min(0.0, ch.insertion_z - extrude - 2 * r_max) - DOMAIN_MARGIN)
    hi = (rc + DOMAIN_MARGIN, top, length + window + 0.01)
    box_walls = ()
    if cfg.collection.enabled:  # the experiment's box (collection.py), level in the lab at this angle
        from jaxchute import collection
        from jaxchute.walls import up_of

        box_walls, up = collection.walls(cfg), up_of(ch.angle_deg)
        corners = np.concatenate([w.corners(up) for w in box_walls])
        lo = tuple(np.minimum(lo, corners.min(axis=0) - DOMAIN_MARGIN))
        hi = tuple(np.maximum(hi, corners.max(axis=0) + DOMAIN_MARGIN))
    n_seg = pipe_segments(cfg) if segments is None else check_segments(segments)
    if n_seg > MAX_PIPE_SEGMENTS:  # the default, on a wide chute or with a tiny resting overlap
        raise ConfigError(
            f"chute.radius = {ch.radius!r}: the default facet count around the half-pipe (pipe_segments) is "
            f"{n_seg}; allowed: at most {MAX_PIPE_SEGMENTS} (export-liggghts --pipe-segments N)"
        )
    seed_insert, seed_distribution, *seed_templates = liggghts_seeds(cfg.insertion.seed, 2 + len(templates))
    theta = math.radians(ch.angle_deg)
    gy, gz = -math.cos(theta), math.sin(theta)
    chunk = run.record_every * max(1, round(CHUNK_STEPS / run.record_every))

    from jaxchute import chute  # the walls (and jax) only now: this module reads LIGGGHTS's outputs without them
    from jaxchute.walls import half_disc

    out.mkdir(parents=True, exist_ok=True)
    if user_meshes:  # the user's STL files, copied as they are (chute.walls = "mesh")
        from jaxchute.mesh import read_stl

        names = [f"mesh{k}_{Path(p).stem}" for k, p in enumerate(user_meshes)]
        chute_walls = {}
        for name, source in zip(names, user_meshes):
            shutil.copyfile(source, out / f"{name}.stl")
            chute_walls[f"{name}.stl"] = len(read_stl(source))
        own = {m.file: m for m in cfg.mesh_material}  # a mesh of its own material: a type of its own
        mesh_types = {}
        for source in user_meshes:
            if source in own:
                mesh_types[source] = (box_type + 1 if cfg.collection.enabled else wall_type + 1) + len(mesh_types)
        wall_fixes = "".join(
            f"fix {name} all mesh/surface file {name}.stl type {mesh_types.get(source, wall_type)}\n"
            for name, source in zip(names, user_meshes)
        )
    else:  # the chute's walls, each meshed by its own `triangles` (walls.py)
        own, mesh_types = {}, {}
        names = ["pipe", "endw"]
        chute_walls = {
            f"{name}.stl": _write_stl(out / f"{name}.stl", name, wall.triangles(n_seg))
            for name, wall in zip(WALL_MESHES, chute.walls(rc, length))
        }
        wall_fixes = (
            f"fix pipe   all mesh/surface file chute_pipe.stl type {wall_type}\n"
            f"fix endw   all mesh/surface file chute_end.stl  type {wall_type}\n"
        )
    facets = {
        **chute_walls,
        # the collection box's walls, each a rectangle at this angle
        **{f"{w.name}.stl": _write_stl(out / f"{w.name}.stl", w.name, w.triangles(n_seg, up)) for w in box_walls},
        "inface.stl": _write_stl(out / "inface.stl", "inface", _rectangle(ch.insertion_z, ins.face_x, ins.face_y)),
        # the chute's cross-section: the half-disc below the rim and the open rectangle above it
        # up to 1 mm under the box's top (a particle knocked over the rim, |x| > Rc, is lost in
        # jaxchute, not exited, also if it slides down the outside of the pipe here)
        "exitface.stl": _write_stl(
            out / "exitface.stl",
            "exitface",
            np.concatenate([half_disc(rc, length, n_seg), _rectangle(length, (-rc, rc), (0.0, top - 0.001))]),
        ),
    }
    (out / CASE).write_text(config_to_toml(cfg), encoding="utf-8")

    walls_doc = (
        "the meshes of chute.mesh, as given"
        if user_meshes
        else f"the half-pipe ({n_seg} facets around: export-liggghts --pipe-segments, default "
        "jaxchute.liggghts.pipe_segments)\n# and the end half-disc"
    )
    if user_meshes:
        chute_doc = f"The chute: the meshes of chute.mesh, exit at z = {length} m."
        wall_names = ", ".join(names)
    else:
        chute_doc = (
            f"The half-pipe\n# (y <= 0, radius {rc} m, 0 <= z <= {length} m) is closed at z = 0, "
            "open at the exit and the rim."
        )
        wall_names = "half-pipe, end wall"
    # the surfaces' types and their keys: the walls [wall]'s; the box [wall]'s E, nu and rolling
    # friction with [collection]'s restitution and friction (as model.box_material); a mesh of
    # its own [[mesh_material]], its own
    box = cfg.collection
    surfaces = {wall_type: w}
    if box_walls:
        surfaces[box_type] = dataclasses.replace(w, restitution=box.restitution, friction=box.friction)
    surfaces.update({t: own[source] for source, t in mesh_types.items()})
    n_types = n_species + len(surfaces)
    types = range(1, n_types + 1)

    def per_type(key):
        values = [getattr(m, key)] * n_species + [getattr(surfaces[t], key) for t in sorted(surfaces)]
        return " ".join(_g(v) for v in values)

    def per_pair(key):
        def value(i, j):  # a particle against a surface: the surface's (of two surfaces, the later's)
            touching = [t for t in (i, j) if t in surfaces]
            return getattr(surfaces[max(touching)] if touching else m, key)

        rows = [[value(i, j) for j in types] for i in types]
        return " &\n    ".join(" ".join(_g(v) for v in row) for row in rows)

    box_doc = (
        f"#   type {box_type}: the collection box (its floor {box.drop} m below the exit's lowest point, level in "
        f"the lab;\n#   restitution {box.restitution}, friction {box.friction}; jaxchute/collection.py)\n"
        if box_walls
        else ""
    )
    mesh_doc = "".join(
        f"#   type {mesh_types[source]}: {name} (its [[mesh_material]])\n"
        for name, source in zip(names, user_meshes)
        if source in mesh_types
    )
    box_fixes = "".join(f"fix {w.name} all mesh/surface file {w.name}.stl type {box_type}\n" for w in box_walls)
    wall_meshes = " ".join([*names, *(w.name for w in box_walls)])
    n_meshes = len(names) + len(box_walls)
    mesh_names = list(names) if user_meshes else []

    per_species = [sum(t[0] == k for t in templates) for k in range(n_species)]
    species_doc = "\n".join(_species_doc(k, s, per_species[k]) for k, s in enumerate(cfg.species))
    names = []  # pts{k+1} for a species of one template, pts{k+1}_{j} for its j-th size class
    for k, _, _ in templates:
        j = sum(name.startswith(f"pts{k + 1}_") for name in names) + 1
        names.append(f"pts{k + 1}" if per_species[k] == 1 else f"pts{k + 1}_{j}")
    template_fixes = "\n".join(
        f"fix {name} all particletemplate/sphere {seed} atom_type {k + 1} "
        f"density constant {_g(m.density)} radius constant {_g(d / 2)}"
        for name, seed, (k, d, _) in zip(names, seed_templates, templates)
    )
    distribution = " &\n    ".join(f"{name} {_g(w)}" for name, (_, _, w) in zip(names, templates))
    fields = ["v_one", "v_flow", "v_fvx", "v_fvy", "v_fvz"]
    species_vars = []
    thermo_cols = [
        "step",
        "atoms",
        "v_time",
        "v_nins",
        "v_nexit",
        "v_mexit",
        "v_nchute",
        "v_nflow",
        "v_vx",
        "v_vy",
        "v_vz",
    ]
    for k in range(1, n_species + 1):
        c = len(fields)  # c_red[c+1] is this species' count
        fields += [f"v_f{k}", f"v_fvx{k}", f"v_fvy{k}", f"v_fvz{k}"]
        species_vars += [f"variable f{k} atom v_flow*(type=={k})"]
        species_vars += [f"variable fv{a}{k} atom v{a}*v_f{k}" for a in "xyz"]
        species_vars += [f"variable n{k} equal c_red[{c + 1}]"]
        species_vars += [
            f"variable v{a}{k} equal c_red[{c + 2 + i}]/(c_red[{c + 1}]+(c_red[{c + 1}]==0))"
            for i, a in enumerate("xyz")
        ]
        thermo_cols += [f"v_n{k}", f"v_vx{k}", f"v_vy{k}", f"v_vz{k}"]
    species_vars = "\n".join(species_vars)
    insert_steps = f"floor((step-1)/{insert_every})*{insert_every}+{insert_every + 1}"
    rest_vars, rest_test, final_dump = "", "", ""
    if box_walls:  # the experiment ends when every bead rests past the chute's end: where they rest
        rest_vars = (
            "variable speed atom sqrt(vx*vx+vy*vy+vz*vz)\n"
            "compute vmax all reduce update_on_run_end yes max v_speed\n"
            "variable vmax equal c_vmax\n"
        )
        rest_test = f"*(v_vmax<{_g(box.rest_speed)})"
        final_dump = (
            f"# where the beads rest (or are at TMAX): read by jaxchute.liggghts.read_final\n"
            f"write_dump all custom {FINAL_DUMP} id type radius x y z vx vy vz modify sort id &\n"
            f'    format "%d %d %.17g %.17g %.17g %.17g %.17g %.17g %.17g"\n'
        )

    rolling, rolling_property = "", ""
    if m.rolling_model != "none":  # the same model on the pair style and the walls, as jaxchute's law
        rolling = f" rolling_friction {m.rolling_model}"
        rolling_property = (
            f"fix m5 all property/global coefficientRollingFriction peratomtypepair {n_types} &\n"
            f"    {per_pair('rolling_friction')}\n"
        )
    moves, removals = mesh_moves(cfg, mesh_names)
    move_fixes = "".join(f"{c}\n" for c in moves)
    fill = _fill_sections(cfg, seed_insert) if cfg.fill.enabled else None
    events_text, removed, last_step = "", set(), 0
    for time, name in removals:
        if time >= run.t_end:
            continue
        step = round(time / run.dt)
        if step > last_step:  # the removals of one step after one run
            if fill:  # the removal's step counted from the settle's end
                events_text += f"variable nremove{step} equal {step}+${{nfill}}\nrun ${{nremove{step}}} upto\n"
            else:
                events_text += f"run {step} upto\n"
            last_step = step
        removed.add(name)
        left = [n for n in wall_meshes.split() if n not in removed]
        events_text += (
            "unfix walls\n"
            f"fix walls  all wall/gran model hertz tangential history{rolling} mesh &\n"
            f"    n_meshes {len(left)} meshes {' '.join(left)}\n"
        )
    if events_text:  # a run of 0 steps sets the new walls' fix up (the loop's runs skip the set-up: pre no)
        events_text = (
            "# ---- the meshes' removals ([[mesh_motion]] remove_at), each at its time\n"
            + events_text
            + "run 0 post no\n\n"
        )
    snapshot_every = run.snapshot_every or (run.record_every if cfg.mesh_motion else 0)
    snapshot_dump = (
        f"# ---- every particle every {snapshot_every} steps: read by jaxchute.liggghts.read_snapshots\n"
        f"dump dall all custom {snapshot_every} {SNAPSHOT_DUMP} id type radius x y z vx vy vz\n"
        f'dump_modify dall sort id format "%d %d %.17g %.17g %.17g %.17g %.17g %.17g %.17g"\n\n'
        if snapshot_every
        else ""
    )
    insertion = (
        fill["insert"]
        if fill
        else f"""\
# packets of {_g(extrude)} m depth behind the face every {insert_every} steps, moving at the insertion
# velocity with no forces until they cross the face
fix ins all insert/stream seed {seed_insert} distributiontemplate pdd nparticles {ins.n_particles} &
    massrate {_g(ins.mass_rate)} vel constant {_g(ins.velocity[0])} {_g(ins.velocity[1])} {_g(ins.velocity[2])} &
    overlapcheck yes insertion_face inface extrude_length {_g(extrude)}
"""
    )
    inflow_dump = (
        ""
        if fill
        else f"""\
# ---- inflow record: every particle at its insertion step (steps 1, {insert_every + 1}, ...), with its
# insertion position and step and its release step
variable nextins equal {insert_steps}
dump dins all custom {insert_every} ins_dump.txt id type radius f_release_fix_insert_stream[1] &
    f_release_fix_insert_stream[2] f_release_fix_insert_stream[3] f_release_fix_insert_stream[4] &
    f_release_fix_insert_stream[5]
dump_modify dins every v_nextins thresh z < {_g(ch.insertion_z)} sort id &
    format "%d %d %.17g %.17g %.17g %.17g %.17g %.17g"

"""
    )
    deck = f"""\
# LIGGGHTS 3.8 deck written by jaxchute export-liggghts: one case of jaxchute.toml (beside this file).
# Run it from this directory:   liggghts -in in.chute
# (a shorter hard stop: liggghts -in in.chute -var TMAX 0.05). It writes log.liggghts (thermo: counts
# and per-species mean velocities of the released particles in the chute), exit_raw.txt (one line
# per particle crossing the exit face), exit_dump.txt (the exit window, to refine the exit times)
# and ins_dump.txt (each inserted particle's insertion and release step); jaxchute.liggghts's
# read_exits, read_thermo and write_replay read them.
#
# Frame: x cross-stream, y normal to the chute floor (up = +y), z downstream. {chute_doc}
# Chute angle {ch.angle_deg} deg, entering through gravity only: g = 9.81 * (0, -cos, sin).
# Atom types:
{species_doc}
#   type {wall_type}: the walls ({wall_names}; the faces use it too but touch nothing)
{box_doc}{mesh_doc}# Seeds (primes > 10000) derived from jaxchute seed {cfg.insertion.seed}.
# Meshes: {", ".join(f"{name} {n} facets" for name, n in facets.items())}.
{fill["doc"] if fill else ""}
variable TMAX index {_g(run.t_end)}

atom_style      granular
atom_modify     map array
boundary        f f f
newton          off
communicate     single vel yes
units           si

region          domain block {_g(lo[0])} {_g(hi[0])} {_g(lo[1])} {_g(hi[1])} {_g(lo[2])} {_g(hi[2])} units box
create_box      {n_types} domain

neighbor        {_g(r_min)} bin
neigh_modify    delay 0

# materials: particle-particle from [material], particle-wall (type {wall_type}) from [wall]
fix m1 all property/global youngsModulus peratomtype {per_type("youngs_modulus")}
fix m2 all property/global poissonsRatio peratomtype {per_type("poisson_ratio")}
fix m3 all property/global coefficientRestitution peratomtypepair {n_types} &
    {per_pair("restitution")}
fix m4 all property/global coefficientFriction peratomtypepair {n_types} &
    {per_pair("friction")}
{rolling_property}
pair_style      gran model hertz tangential history{rolling}
pair_coeff      * *

timestep        {_g(run.dt)}
{fill["clock"] if fill else ""}
fix gravi all gravity {GRAVITY} vector 0.0 {_g(gy)} {_g(gz)}

# walls: {walls_doc}
{wall_fixes}{box_fixes}{move_fixes}fix walls  all wall/gran model hertz tangential history{rolling} mesh &
    n_meshes {n_meshes} meshes {wall_meshes}

# faces for insertion and exit counting (not walls)
fix inface   all mesh/surface/planar file inface.stl   type {wall_type}
fix exitface all mesh/surface/planar file exitface.stl type {wall_type}

{template_fixes}
fix pdd all particledistribution/discrete {seed_distribution} {len(templates)} {distribution}

{insertion}
fix integr all nve/sphere

fix exitc all massflow/mesh mesh exitface vec_side 0. 0. 1. count once file exit_raw.txt writeTime

# ---- thermo: particles in the chute (inside the pipe, or above it within the rim) and, of them,
# those released by insert/stream (column 5 of its per-atom record is the release step)
region inpipe cylinder z 0.0 0.0 {_g(rc)} 0.0 {_g(length)} units box
region aboverim block {_g(-rc)} {_g(rc)} 0.0 {_g(hi[1])} 0.0 {_g(length)} units box
region chuteR union 2 inpipe aboverim
variable one  atom 1.0
variable flow atom {"1.0" if fill else "step>=f_release_fix_insert_stream[5]"}
variable fvx  atom vx*v_flow
variable fvy  atom vy*v_flow
variable fvz  atom vz*v_flow
{species_vars}
compute red all reduce/region chuteR sum {" ".join(fields)}
variable time   equal {"step*dt-v_tfill" if fill else "step*dt"}
variable nins   equal f_ins[1]
variable nexit  equal f_exitc[2]
variable mexit  equal f_exitc[1]
variable nchute equal c_red[1]
variable nflow  equal c_red[2]
variable vx     equal c_red[3]/(c_red[2]+(c_red[2]==0))
variable vy     equal c_red[4]/(c_red[2]+(c_red[2]==0))
variable vz     equal c_red[5]/(c_red[2]+(c_red[2]==0))
{fill["settle"] if fill else ""}
thermo_style    custom {" ".join(thermo_cols)}
thermo_modify   lost ignore norm no
thermo          {run.record_every}
thermo_modify   format float %.10g

{inflow_dump}
# ---- exit window: particles within {_g(window)} m of z = {length} every {exit_every} steps, to interpolate
# each crossing time (exit_raw.txt prints the step time to 4 digits)
dump dexit all custom {exit_every} exit_dump.txt id type x y z vx vy vz
dump_modify dexit thresh z > {_g(length - window)} sort id format "%d %d %.17g %.17g %.17g %.17g %.17g %.17g"

# ---- run in chunks of {chunk} steps until every particle has been inserted and has left the chute
# (exited or lost), or t >= TMAX
variable nstepmax equal round(${{TMAX}}/{_g(run.dt)}){"+${nfill}" if fill else ""}
variable left equal v_nstepmax-step
variable nrun equal v_left+({chunk}<v_left)*({chunk}-v_left)
{rest_vars}variable done equal {"" if fill else f"(v_nins>={ins.n_particles})*"}(v_nchute==0){rest_test}
variable over equal step>=v_nstepmax
{snapshot_dump}{fill["setup"] if fill else ""}{events_text}label runloop
run ${{nrun}} pre no post no
print "CHECK t=${{time}} nins=${{nins}} nchute=${{nchute}} nexit=${{nexit}}"
if "${{done}} == 1" then "jump SELF finished"
if "${{over}} == 1" then "jump SELF finished"
jump SELF runloop
label finished
print "FINISHED t=${{time}} nins=${{nins}} nchute=${{nchute}} nexit=${{nexit}}"
{final_dump}"""
    path = out / DECK
    path.write_text(deck, encoding="utf-8")
    return path


# --------------------------------------------------------------------------------------------
# Readers.
# --------------------------------------------------------------------------------------------


def _read_dump(path: Path) -> dict[str, np.ndarray]:
    """A LAMMPS text dump as one array per column (all frames stacked) plus `step`."""
    columns, rows, steps = None, [], []
    lines = iter(path.read_text().splitlines())
    for line in lines:
        if line.startswith("ITEM: TIMESTEP"):
            step = int(next(lines))
        elif line.startswith("ITEM: NUMBER OF ATOMS"):
            count = int(next(lines))
        elif line.startswith("ITEM: ATOMS"):
            columns = line.split()[2:]
            for _ in range(count):
                rows.append([float(v) for v in next(lines).split()])
            steps += [step] * count
    if columns is None:
        return {}
    data = np.array(rows, dtype=float).reshape(-1, len(columns))
    out = {c: data[:, i] for i, c in enumerate(columns)}
    out["step"] = np.array(steps, dtype=np.int64)
    return out


def read_exits(out_dir) -> dict[str, np.ndarray]:
    """The particles that left through the exit face of a deck's run, sorted by exit time:
    `time` (s, crossing of z = L interpolated within the exit window's records), `id`, `species`
    (0-based), `diameter` (m) and `velocity` (n, 3) (m/s, at the crossing)."""
    out = Path(out_dir)
    cfg = load_config(out / CASE)
    length, dt = cfg.chute.length, cfg.run.dt
    # exit_raw.txt: id, step time, diameter, x, y, z, vx, vy, vz, each to 4 digits
    lines = (out / "exit_raw.txt").read_text().splitlines()
    raw = np.array([line.split() for line in lines if line.strip() and not line.startswith("#")], dtype=float).reshape(
        -1, 9
    )
    ids = raw[:, 0].astype(np.int64)
    time, velocity = raw[:, 1].copy(), raw[:, 6:9].copy()
    # the templates' diameters: the nearest to exit_raw's 4 digits is the particle's
    template_species, diameters = (np.array(c) for c in zip(*[(k, d) for k, d, _ in templates_of(cfg)]))
    template = np.argmin(np.abs(raw[:, 2, None] - diameters[None, :]), axis=1)
    species = template_species[template]
    window = _read_dump(out / "exit_dump.txt")
    if window:
        order = np.lexsort((window["step"], window["id"]))
        w = {k: v[order] for k, v in window.items()}
        z, v = w["z"], np.stack([w["vx"], w["vy"], w["vz"]], axis=1)
        crossing = np.flatnonzero((w["id"][:-1] == w["id"][1:]) & (z[:-1] < length) & (z[1:] >= length))
        first = {int(w["id"][i]): i for i in crossing[::-1]}  # the first crossing of each id
        for j, pid in enumerate(ids):
            i = first.get(int(pid))
            if i is None:
                continue  # no record on both sides of the face: keep exit_raw's values
            frac = (length - z[i]) / (z[i + 1] - z[i])
            time[j] = (w["step"][i] + frac * (w["step"][i + 1] - w["step"][i])) * dt
            velocity[j] = v[i] + frac * (v[i + 1] - v[i])
            species[j] = int(w["type"][i]) - 1
    order = np.argsort(time, kind="stable")
    return {
        "time": time[order],
        "id": ids[order],
        "species": species[order],
        "diameter": diameters[template][order],
        "velocity": velocity[order],
    }


def read_snapshots(out_dir, dt: float) -> list[dict[str, np.ndarray]]:
    """Every particle at each dumped step of a deck's run (all_dump.txt), one dict per frame
    sorted by id: `time` (s; the step times dt), `id`, `species` (0-based), `diameter` (m),
    `position` (n, 3) m and `velocity` (n, 3) m/s in the chute frame."""
    dump = _read_dump(Path(out_dir) / SNAPSHOT_DUMP)
    frames = []
    for step in np.unique(dump.get("step", np.zeros(0, np.int64))):
        rows = np.flatnonzero(dump["step"] == step)
        rows = rows[np.argsort(dump["id"][rows], kind="stable")]
        frames.append(
            {
                "time": float(step) * dt,
                "id": dump["id"][rows].astype(np.int64),
                "species": (dump["type"][rows] - 1).astype(np.int64),
                "diameter": 2 * dump["radius"][rows],
                "position": np.stack([dump[a][rows] for a in "xyz"], axis=1),
                "velocity": np.stack([dump[f"v{a}"][rows] for a in "xyz"], axis=1),
            }
        )
    return frames


def read_final(out_dir) -> dict[str, np.ndarray]:
    """Where the beads of an experiment deck's run ended (final_dump.txt), sorted by id: `id`,
    `species` (0-based), `diameter` (m), `position` (n, 3) m and `velocity` (n, 3) m/s in the
    chute frame. Beads that left LIGGGHTS's domain are not in it."""
    dump = _read_dump(Path(out_dir) / FINAL_DUMP)
    if not dump:
        raise ValueError(f"{Path(out_dir) / FINAL_DUMP}: no beads recorded")
    order = np.argsort(dump["id"], kind="stable")
    return {
        "id": dump["id"][order].astype(np.int64),
        "species": (dump["type"][order] - 1).astype(np.int64),
        "diameter": 2 * dump["radius"][order],
        "position": np.stack([dump[a][order] for a in "xyz"], axis=1),
        "velocity": np.stack([dump[f"v{a}"][order] for a in "xyz"], axis=1),
    }


def read_thermo(log) -> dict[str, np.ndarray]:
    """The thermo series of a deck's log.liggghts: `time` (T,) s, `step`, `n_inserted`, `n_exited`,
    `n_in_chute` (released particles in the chute), `velocity_mean` (T, 3) m/s and per species
    `n_by_species` (T, S) and `velocity_mean_by_species` (T, S, 3) (NaN where none), as
    jaxchute's series. Repeated steps (each `run` chunk prints its first step again) are kept once;
    of a log with several thermo styles (a fill's settle, then the run proper), the last one's rows."""
    header, rows = None, {}
    for line in Path(log).read_text().splitlines():
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "Step":
            if tok != header:  # a new thermo_style (after a fill's settle): its rows only
                header, rows = tok, {}
            continue
        if header is None or len(tok) != len(header):
            continue
        try:
            values = [float(t) for t in tok]
        except ValueError:
            continue
        rows[int(values[0])] = values
    if header is None or not rows:
        raise ValueError(f"{log}: no thermo output")
    data = np.array([rows[s] for s in sorted(rows)])
    # the log names a thermo column v_NAME as NAME
    col = {name.removeprefix("v_"): data[:, i] for i, name in enumerate(header)}
    n_species = sum(1 for name in col if name.startswith("n") and name[1:].isdigit())

    def mean(n, suffix=""):
        v = np.stack([col[f"v{a}{suffix}"] for a in "xyz"], axis=-1)
        return np.where(n[:, None] > 0, v, np.nan)

    species = range(1, n_species + 1)
    return {
        "time": col["time"],
        "step": col["Step"].astype(np.int64),
        "n_inserted": col["nins"].astype(np.int64),
        "n_exited": col["nexit"].astype(np.int64),
        "n_in_chute": col["nflow"].astype(np.int64),
        "velocity_mean": mean(col["nflow"]),
        "n_by_species": np.stack([col[f"n{k}"] for k in species], axis=1).astype(np.int64),
        "velocity_mean_by_species": np.stack([mean(col[f"n{k}"], str(k)) for k in species], axis=1),
    }


def read_inflow(out_dir) -> dict[str, np.ndarray]:
    """LIGGGHTS's inflow from the deck's ins_dump.txt, one entry per particle sorted by release:
    `id`, `species`, `diameter` (m), `insert_time` (s), `position` (n, 3) m where it was inserted,
    `release_time` (s, the step insert/stream releases it) and `release_position` (n, 3) m."""
    out = Path(out_dir)
    cfg = load_config(out / CASE)
    dt = cfg.run.dt
    dump = _read_dump(out / "ins_dump.txt")
    if not dump:
        raise ValueError(f"{out / 'ins_dump.txt'}: no particles recorded")
    ids, first = np.unique(dump["id"].astype(np.int64), return_index=True)  # a record per id
    rec = {k: v[first] for k, v in dump.items()}
    col = "f_release_fix_insert_stream[{}]".format
    position = np.stack([rec[col(i)] for i in (1, 2, 3)], axis=1)
    insert_step, release_step = rec[col(4)], rec[col(5)]
    # while waiting, insert/stream moves a particle at the face-normal part of the velocity
    v_normal = np.array([0.0, 0.0, cfg.insertion.velocity[2]])
    release_position = position + ((release_step - insert_step) * dt)[:, None] * v_normal
    order = np.argsort(release_step, kind="stable")
    return {
        "id": ids[order],
        "species": (rec["type"][order] - 1).astype(np.int64),
        "diameter": 2 * rec["radius"][order],
        "insert_time": insert_step[order] * dt,
        "position": position[order],
        "release_time": release_step[order] * dt,
        "release_position": release_position[order],
    }


def write_replay(out_dir, path=None) -> Path:
    """Write the deck run's inflow as a CSV that jaxchute's `insertion.replay` reads (the layout of
    the reference's insert_*.csv); default out_dir/insert.csv. Returns its path."""
    inflow = read_inflow(out_dir)
    path = Path(out_dir) / "insert.csv" if path is None else Path(path)
    lines = ["t_release_s,id,diameter_m,x_m,y_m,t_insert_s,z_insert_m"]
    for t, i, d, (x, y, _), t_ins, (_, _, z_ins) in zip(
        inflow["release_time"],
        inflow["id"],
        inflow["diameter"],
        inflow["release_position"],
        inflow["insert_time"],
        inflow["position"],
    ):
        lines.append(f"{float(t)!r},{int(i)},{float(d)!r},{float(x)!r},{float(y)!r},{float(t_ins)!r},{float(z_ins)!r}")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path
