"""Golden results of the engine, and a bit-for-bit comparison of two recordings.

    python -m experiments.tools.golden record OUTDIR [--only SUBSTRING ...] [--in-process]
    python -m experiments.tools.golden compare DIR_A DIR_B [--full]
    python -m experiments.tools.golden consistency DIR

`record` computes a fixed set of items and writes, per item NAME, `NAME.npz` (its arrays) and
`NAME.json` (its scalars and attributes, each with its dtype and its exact bits), plus
`manifest.json` (the items, the wall seconds of each job, the code's git commit, versions):

- run_{f32,f64}_a{20,40}_s{0,1}: `simulate` of configs/small.toml at each angle, seed, precision;
- sweep_{f32,f64}_a{20,40}_s{0,1}: the same cases as one 2x2 `sweep` per precision;
- gradient_f64: value, jvp (d/d angle) and grad (every Params field) of the smooth scalars of a
  short float64 rollout, set up as tests/test_gradients.py;
- optimise: the /optimisation group of `python -m jaxchute optimise` (2 iterations, 1 seed);
- validation_collision_v{0.1,1,3}, validation_incline_a{15,30}_mu{...}: jaxchute.validation.

Each job (one single run, one sweep, the gradient, the optimiser, the validation table) runs in a
fresh Python process by default, so that no item depends on what ran before it in the same
process (e.g. list sizes an engine learned on an earlier case); `--in-process` runs them all in
this one, in the same order.

`compare` says, for every item and every array and scalar, whether A and B are bitwise equal;
where not, the largest absolute and relative difference (and for exits the counts, matching
particles by their release time); exit status 1 if anything differs. Fields an item marks
*internal* (list capacities, overflow counts, the resolved config text) are compared and shown,
but do not make the exit status 1; *meta* fields (wall times) are never compared.

`consistency` compares, within one recording, each single run with the same case of the sweep.

HOW EACH ITEM IS COMPUTED lives only in the adapter functions right below (one per item kind),
which return plain `Item`s of numpy arrays and Python scalars. When the engine's API changes,
adapt those functions and nothing else: the saving and comparing code below them uses no jaxchute.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from experiments.common import ROOT

SMALL = ROOT / "configs" / "small.toml"
PRECISIONS = ("float32", "float64")
ANGLES = (20.0, 40.0)
SEEDS = (0, 1)
COLLISION_SPEEDS = (0.1, 1.0, 3.0)
INCLINES = ((15.0, 0.3), (30.0, 0.3), (30.0, 0.05))


@dataclasses.dataclass
class Item:
    """One recorded item: `data` (compared: arrays and scalars), `internal` (compared and shown,
    not counted as a difference) and `meta` (saved, never compared)."""

    data: dict
    internal: dict = dataclasses.field(default_factory=dict)
    meta: dict = dataclasses.field(default_factory=dict)


# =================================================================================================
# ADAPTERS: how to compute each item with today's API. The only code here that calls jaxchute.
# =================================================================================================


def _small_config(precision, overrides=()):
    import jaxchute

    return jaxchute.load_config(SMALL, overrides=[f'run.precision="{precision}"', *overrides])


def item_of_results(r) -> Item:
    """A `Results` (of `simulate` or of one case of `sweep`) as an Item: the exits, every series
    array, the exit-time bins, the scalar fields and the run's attributes."""
    data = {
        "exit_time": r.exit_time,
        "exit_species": r.exit_species,
        "exit_velocity": r.exit_velocity,
        "exit_release_time": r.exit_release_time,
    }
    data.update({f"series.{k}": v for k, v in sorted(r.series.items())})
    data.update({f"bins.{k}": getattr(r.bins, k) for k in ("edges", "count", "volume", "phi_large")})
    data.update(
        angle_deg=r.angle_deg,
        seed=r.seed,
        n_inserted=r.n_inserted,
        n_exited=r.n_exited,
        n_lost=r.n_lost,
        S=r.segregation_intensity,
        S_w=r.segregation_intensity_weighted,
        noise_floor=r.segregation_noise_floor,
        noise_floor_w=r.segregation_noise_floor_weighted,
    )
    internal_keys = {
        "n_overflows",
        "neighbor_capacity",
        "cell_capacity",
        "contact_capacity",
        "wall_contact_capacity",
        "sweep_n_cases",
        "sweep_n_slots",
        "sweep_n_devices",
    }
    meta_keys = {"wall_time_s"}
    internal, meta = {"config_toml": r.config_toml}, {}
    for k, v in sorted(r.extra_attrs.items()):
        (meta if k in meta_keys else internal if k in internal_keys else data)[k] = v
    return Item(data, internal, meta)


def compute_run(precision, angle, seed) -> Item:
    """One case of configs/small.toml: `jaxchute.simulate(cfg, angle_deg=, seed=)`."""
    import jaxchute

    return item_of_results(jaxchute.simulate(_small_config(precision), angle_deg=angle, seed=seed))


def compute_sweep(precision, angles, seeds) -> dict:
    """The grid as one `jaxchute.sweep.sweep(cfg, angles, seeds)`: {(angle, seed): Item}."""
    from jaxchute.sweep import sweep

    results = sweep(_small_config(precision), list(angles), list(seeds))
    return {(float(r.angle_deg), int(r.seed)): item_of_results(r) for r in results}


# tests/test_gradients.py's case (9 cm chute, dt 2e-5 s, float64, 45 degrees, 4000 steps from
# t = 0 to a flowing state), with a shorter rollout: 300 steps, checkpointed every 30.
GRADIENT_OVERRIDES = [
    'run.precision="float64"',
    "run.dt=2e-5",
    "run.t_end=0.12",
    "run.record_every=500",
    "chute.length=0.09",
]
GRADIENT_ANGLE, GRADIENT_START, GRADIENT_ROLLOUT, GRADIENT_CHECKPOINT = 45.0, 4000, 300, 30


def compute_gradient() -> Item:
    """Value, forward-mode derivative along the angle and reverse-mode gradient (every Params
    field) of (smooth S_w, mean exit speed, mean downstream velocity) after the rollout:
    `gradients.start`, `gradients.scalar_of_run`, `gradients.forward` (its value: jvp_value) and
    `gradients.reverse` (grad_value)."""
    import jax.numpy as jnp

    from jaxchute import gradients as gr
    from jaxchute import objective as obj
    from jaxchute.config import load_config
    from jaxchute.insertion import make_inflow
    from jaxchute.state import EXITED, FLOWING

    config = load_config(SMALL, GRADIENT_OVERRIDES)
    from jaxchute.model import build

    model = build(config)
    params = gr.params_of(config, GRADIENT_ANGLE)
    begin = gr.start(model, make_inflow(config, seed=0), params, GRADIENT_START)
    state, nbrs = begin.state, begin.nbrs
    n_species = len(config.species)

    def scalars(final, particles):
        exits = obj.exits_of(final, particles, n_species)
        flowing = final.status == FLOWING
        return jnp.stack(
            [
                obj.segregation_intensity_weighted(exits, config.analysis.bin_width, config.analysis.smoothing, 8),
                obj.mean_exit_speed(exits),
                jnp.sum(jnp.where(flowing, final.velocity[:, 2], 0.0)) / jnp.sum(flowing),
            ]
        )

    f = gr.scalar_of_run(model, begin, GRADIENT_ROLLOUT, scalars, checkpoint_every=GRADIENT_CHECKPOINT)
    t0 = time.perf_counter()
    v_jvp, d_angle = gr.forward(f)(params, state, nbrs)
    v_grad, grads = gr.reverse(f)(params, state, nbrs)
    data = {
        "scalar_names": "S_w smooth, mean exit speed, mean downstream velocity",
        "start_step": int(state.step),
        "start_n_exited": int(jnp.sum(state.status == EXITED)),
        "start_n_flowing": int(jnp.sum(state.status == FLOWING)),
        "start_position": np.asarray(state.position),
        "start_velocity": np.asarray(state.velocity),
        "jvp_value": np.asarray(v_jvp),
        "jvp_d_angle_deg": np.asarray(d_angle),
        "grad_value": np.asarray(v_grad),
    }
    data.update({f"grad_d_{name}": np.asarray(g) for name, g in zip(gr.Params._fields, grads)})
    return Item(data, meta={"derivatives_wall_s": time.perf_counter() - t0})


OPTIMISE_ARGS = ["--steps", "2", "--seeds", "0"]


def compute_optimise(workdir) -> Item:
    """`python -m jaxchute optimise configs/small.toml --steps 2 --seeds 0 --out FILE.h5`: every
    dataset and attribute of the file's /optimisation group."""
    import h5py

    out = Path(workdir) / "optimise.h5"
    cmd = [sys.executable, "-m", "jaxchute", "optimise", str(SMALL), *OPTIMISE_ARGS, "--out", str(out)]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({done.returncode}):\n{done.stderr[-3000:]}")
    data = {}
    with h5py.File(out, "r") as f:
        group = f["optimisation"]

        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                data[name] = obj[()]
            for k, v in obj.attrs.items():
                data[f"{name}@{k}"] = v

        for k, v in group.attrs.items():
            data[f"@{k}"] = v
        group.visititems(visit)
        data["n_runs"] = len(f["runs"])
    data = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in data.items()}
    return Item(data, meta={"command": " ".join(cmd[1:]), "stdout": done.stdout})


def compute_collision(v_rel) -> Item:
    """`jaxchute.validation.collision(v_rel)` (float64)."""
    from jaxchute import validation

    return Item(dict(validation.collision(v_rel)))


def compute_incline(angle_deg, friction) -> Item:
    """`jaxchute.validation.incline(angle_deg, friction)` (float64)."""
    from jaxchute import validation

    return Item(dict(validation.incline(angle_deg, friction)))


def environment() -> dict:
    """Versions and devices (for the manifest; never compared)."""
    import jax

    import jaxchute

    return {
        "jax": jax.__version__,
        "jaxlib": getattr(jax.lib, "__version__", ""),
        "numpy": np.__version__,
        "python": platform.python_version(),
        "machine": platform.platform(),
        "devices": [str(d) for d in jax.devices()],
        "jaxchute_file": jaxchute.__file__,
        "XLA_FLAGS": os.environ.get("XLA_FLAGS", ""),
        "JAXCHUTE_CACHE_DIR": os.environ.get("JAXCHUTE_CACHE_DIR"),
    }


# =================================================================================================
# The fixed set, its names and jobs (one process each). No jaxchute below this line.
# =================================================================================================


def _short(precision):
    return {"float32": "f32", "float64": "f64"}[precision]


def _case_name(kind, precision, angle, seed):
    return f"{kind}_{_short(precision)}_a{angle:g}_s{seed}"


def jobs() -> dict:
    """job name -> function(workdir) returning {item name: Item}, in recording order."""
    out = {}
    for p in PRECISIONS:
        for a in ANGLES:
            for s in SEEDS:
                out[_case_name("run", p, a, s)] = lambda w, p=p, a=a, s=s: {
                    _case_name("run", p, a, s): compute_run(p, a, s)
                }
    for p in PRECISIONS:
        out[f"sweep_{_short(p)}"] = lambda w, p=p: {
            _case_name("sweep", p, a, s): item for (a, s), item in compute_sweep(p, ANGLES, SEEDS).items()
        }
    out["gradient_f64"] = lambda w: {"gradient_f64": compute_gradient()}
    out["optimise"] = lambda w: {"optimise": compute_optimise(w)}

    def validation(w):
        items = {f"validation_collision_v{v:g}": compute_collision(v) for v in COLLISION_SPEEDS}
        items.update({f"validation_incline_a{a:g}_mu{mu:g}": compute_incline(a, mu) for a, mu in INCLINES})
        return items

    out["validation"] = validation
    return out


# ------------------------------------------------------------------------------------------ saving


def _json_value(x):
    if isinstance(x, float) and not math.isfinite(x):
        return repr(x)
    return x


def encode_scalar(v) -> dict:
    """A scalar (or string, or None) as {"dtype", "value" (readable), "bits" (hex of its bytes)}."""
    if v is None:
        return {"dtype": "none", "value": None}
    if isinstance(v, (str, bytes, np.str_, np.bytes_)):
        return {"dtype": "str", "value": v.decode() if isinstance(v, bytes) else str(v)}
    a = np.asarray(v)
    if a.dtype == object or a.ndim != 0:
        return {"dtype": "repr", "value": repr(v)}
    return {"dtype": a.dtype.name, "value": _json_value(a.item()), "bits": a.tobytes().hex()}


def _is_array(v):
    return not isinstance(v, (str, bytes)) and v is not None and np.ndim(v) >= 1


INTERNAL_PREFIX = "internal__"


def save_item(outdir, name, item: Item):
    outdir = Path(outdir)
    arrays, record = {}, {"name": name, "arrays": {}, "scalars": {}, "internal": {}, "meta": {}}
    for section, fields, prefix in (("scalars", item.data, ""), ("internal", item.internal, INTERNAL_PREFIX)):
        for k, v in fields.items():
            if _is_array(v):
                a = np.ascontiguousarray(np.asarray(v))
                arrays[prefix + k] = a
                record["arrays"][prefix + k] = {"dtype": a.dtype.name, "shape": list(a.shape)}
            else:
                record[section][k] = encode_scalar(v)
    record["meta"] = {
        k: (v if isinstance(v, (str, int, float, bool, type(None))) else repr(v)) for k, v in item.meta.items()
    }
    np.savez_compressed(outdir / f"{name}.npz", **arrays)
    (outdir / f"{name}.json").write_text(json.dumps(record, indent=1, sort_keys=False) + "\n")


def load_item(directory, name):
    """(arrays, scalars, internal_arrays, internal_scalars, meta) of a recorded item."""
    directory = Path(directory)
    record = json.loads((directory / f"{name}.json").read_text())
    with np.load(directory / f"{name}.npz", allow_pickle=False) as z:
        everything = {k: z[k] for k in z.files}
    arrays = {k: v for k, v in everything.items() if not k.startswith(INTERNAL_PREFIX)}
    internal_arrays = {k[len(INTERNAL_PREFIX) :]: v for k, v in everything.items() if k.startswith(INTERNAL_PREFIX)}
    return arrays, record["scalars"], internal_arrays, record["internal"], record["meta"]


def item_names(directory):
    return sorted(p.stem for p in Path(directory).glob("*.json") if p.name != "manifest.json")


def _git(*args):
    try:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()
    except Exception:  # noqa: BLE001
        return ""


def run_job(job, outdir):
    with tempfile.TemporaryDirectory() as work:
        items = jobs()[job](work)
    for name, item in items.items():
        save_item(outdir, name, item)
    return sorted(items)


def cmd_record(args):
    outdir = Path(args.outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    selected = [j for j in jobs() if not args.only or any(s in j for s in args.only)]
    manifest = {
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "git_commit": _git("rev-parse", "HEAD"),
        "git_dirty": bool(_git("status", "--porcelain", "--untracked-files=no")),
        "mode": "in-process" if args.in_process else "one process per job",
        "jobs": {},
    }
    t_all = time.perf_counter()
    for job in selected:
        t0 = time.perf_counter()
        print(f"golden record: {job} ...", file=sys.stderr, flush=True)
        if args.in_process:
            names = run_job(job, outdir)
        else:
            done = subprocess.run(
                [sys.executable, "-m", __spec__.name, "_job", job, str(outdir)],
                cwd=ROOT,
                capture_output=True,
                text=True,
            )
            if done.returncode != 0:
                sys.stderr.write(done.stderr[-5000:])
                raise SystemExit(f"golden record: job {job} failed ({done.returncode})")
            names = json.loads(done.stdout.strip().splitlines()[-1])
        wall = time.perf_counter() - t0
        manifest["jobs"][job] = {"items": names, "wall_s": round(wall, 2)}
        print(f"golden record: {job}: {len(names)} item(s) in {wall:.1f} s", file=sys.stderr, flush=True)
    manifest["total_wall_s"] = round(time.perf_counter() - t_all, 2)
    if args.in_process:
        manifest["environment"] = environment()
    else:
        done = subprocess.run([sys.executable, "-m", __spec__.name, "_env"], cwd=ROOT, capture_output=True, text=True)
        manifest["environment"] = json.loads(done.stdout.strip().splitlines()[-1]) if done.returncode == 0 else {}
    path = outdir / "manifest.json"
    if path.exists() and args.only:  # a partial record adds to the manifest of the full one
        old = json.loads(path.read_text())
        old["jobs"].update(manifest["jobs"])
        manifest = old | {k: v for k, v in manifest.items() if k != "jobs"} | {"jobs": old["jobs"]}
    path.write_text(json.dumps(manifest, indent=1) + "\n")
    print(f"golden record: {len(selected)} job(s) in {manifest['total_wall_s']:.1f} s -> {outdir}", file=sys.stderr)
    return 0


# ------------------------------------------------------------------------------------------ comparing


def _decode(s):
    """A scalar's numpy value (None for str / none / repr)."""
    if "bits" not in s:
        return None
    return np.frombuffer(bytes.fromhex(s["bits"]), dtype=np.dtype(s["dtype"]))[0]


def _differences(a, b):
    """(max abs difference, max relative difference, NaN mismatches) of equal-shape numeric arrays."""
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype == bool or b.dtype == bool:
        a, b = a.astype(np.int64), b.astype(np.int64)
    a, b = a.astype(np.float64), b.astype(np.float64)
    nan_a, nan_b = np.isnan(a), np.isnan(b)
    both = ~nan_a & ~nan_b
    nan_mismatch = int(np.sum(nan_a != nan_b))
    if not np.any(both):
        return 0.0, 0.0, nan_mismatch
    d = np.abs(a[both] - b[both])
    scale = np.maximum(np.abs(a[both]), np.abs(b[both]))
    rel = np.where(scale > 0, d / np.where(scale > 0, scale, 1.0), 0.0)
    return float(d.max()), float(rel.max()), nan_mismatch


def _same_bits(a, b):
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


EXIT_FIELDS = ("exit_time", "exit_species", "exit_velocity", "exit_release_time")


def match_exits(ta, ra, tb, rb):
    """Indices (ia, ib) of the same particles in two exit lists, matched by their release time
    (exact, where unique within each list, as for one inflow), in A's order; else None, None."""
    if len(np.unique(ra)) == len(ra) and len(np.unique(rb)) == len(rb):
        _, ia, ib = np.intersect1d(ra, rb, return_indices=True)
        order = np.argsort(ia, kind="stable")
        return ia[order], ib[order], "matched by release time"
    return None, None, "release times not unique: not matched"


def exit_summary(arrays_a, arrays_b):
    """Counts of exits in A and B, how many particles exit in both, and the largest |exit time
    difference| (s) and |exit velocity difference| (m/s) among those, or None without exits."""
    if "exit_time" not in arrays_a or "exit_time" not in arrays_b:
        return None
    ta, tb = arrays_a["exit_time"], arrays_b["exit_time"]
    ra, rb = arrays_a.get("exit_release_time", ta), arrays_b.get("exit_release_time", tb)
    ia, ib, how = match_exits(ta, ra, tb, rb)
    if ia is None:  # fall back to the common leading part, by order
        n = min(len(ta), len(tb))
        pa = pb = np.arange(n)
        how = f"{how}; first {n} by exit order"
    else:
        pa, pb = ia, ib
    dt = float(np.max(np.abs(ta[pa] - tb[pb]))) if len(pa) else 0.0
    dv = (
        float(np.max(np.abs(arrays_a["exit_velocity"][pa] - arrays_b["exit_velocity"][pb])))
        if len(pa) and "exit_velocity" in arrays_a and "exit_velocity" in arrays_b
        else float("nan")
    )
    n_both = len(pa) if ia is not None else None
    return {
        "n_a": len(ta),
        "n_b": len(tb),
        "n_both": n_both if n_both is not None else "?",
        "only_a": len(ta) - len(ia) if ia is not None else "?",
        "only_b": len(tb) - len(ib) if ib is not None else "?",
        "max_dt": dt,
        "max_dv": dv,
        "how": how,
        "ia": ia,
        "ib": ib,
    }


def compare_arrays(a, b):
    """(equal, max abs, max rel, note)."""
    if a is None or b is None:
        return False, None, None, "only in " + ("B" if a is None else "A")
    if _same_bits(a, b):
        return True, 0.0, 0.0, ""
    notes = []
    if a.dtype != b.dtype:
        notes.append(f"dtype {a.dtype} vs {b.dtype}")
    if a.shape != b.shape:
        notes.append(f"shape {a.shape} vs {b.shape}")
        if a.ndim == b.ndim and a.ndim >= 1 and a.shape[1:] == b.shape[1:]:
            n = min(a.shape[0], b.shape[0])  # the common leading part
            a, b = a[:n], b[:n]
            notes.append(f"diffs over the first {n}")
        else:
            return False, None, None, "; ".join(notes)
    if a.dtype.kind in "biuf" and b.dtype.kind in "biuf":
        d, r, nan = _differences(a, b)
        if nan:
            notes.append(f"{nan} NaN mismatches")
        if d == 0 and not nan and a.dtype == b.dtype and not any(n.startswith("shape") for n in notes):
            notes.append("equal values, different bits (e.g. -0.0 or NaN payloads)")
        return False, d, r, "; ".join(notes)
    notes.append(f"{a.size - int(np.sum(a == b))} elements differ")
    return False, None, None, "; ".join(notes)


def compare_scalars(a, b):
    if a is None or b is None:
        return False, None, None, "only in " + ("B" if a is None else "A")
    if a == b:
        return True, 0.0, 0.0, ""
    va, vb = _decode(a), _decode(b)
    if va is not None and vb is not None and va.dtype.kind in "biuf" and vb.dtype.kind in "biuf":
        d, r, nan = _differences(np.array([va]), np.array([vb]))
        note = f"{a['value']!r} vs {b['value']!r}"
        if a["dtype"] != b["dtype"]:
            note += f" (dtype {a['dtype']} vs {b['dtype']})"
        return False, d, r, note
    return False, None, None, f"{str(a.get('value'))[:60]!r} vs {str(b.get('value'))[:60]!r}"


def compare_items(dir_a, name_a, dir_b, name_b):
    """Rows (field, kind, equal, max abs, max rel, note) of one item against another, and the
    exit summary (or None)."""
    arr_a, sc_a, iarr_a, isc_a, _ = load_item(dir_a, name_a)
    arr_b, sc_b, iarr_b, isc_b, _ = load_item(dir_b, name_b)
    exits = exit_summary(arr_a, arr_b)
    rows = []
    for kind, (xa, xb, fn) in (
        ("data", (arr_a, arr_b, compare_arrays)),
        ("data", (sc_a, sc_b, compare_scalars)),
        ("internal", (iarr_a, iarr_b, compare_arrays)),
        ("internal", (isc_a, isc_b, compare_scalars)),
    ):
        for k in list(xa) + [k for k in xb if k not in xa]:
            a, b = xa.get(k), xb.get(k)
            if (
                fn is compare_arrays
                and k in EXIT_FIELDS
                and a is not None
                and b is not None
                and a.shape != b.shape
                and exits is not None
                and exits["ia"] is not None
            ):
                # other exits: compare the particles that exit in both (matched by release time)
                equal, d, r, note = compare_arrays(a[exits["ia"]], b[exits["ib"]])
                rows.append(
                    (
                        k,
                        kind,
                        False,
                        d,
                        r,
                        f"shape {a.shape} vs {b.shape}; diffs over the {exits['n_both']} "
                        f"particles exiting in both{'; ' + note if note else ''}",
                    )
                )
            else:
                rows.append((k, kind, *fn(a, b)))
    return rows, exits


def _g(x):
    return "" if x is None else ("0" if x == 0 else f"{x:.3g}")


def cmd_compare(args):
    names_a, names_b = item_names(args.dir_a), item_names(args.dir_b)
    names = names_a + [n for n in names_b if n not in names_a]
    lines = [f"# golden compare: A = {args.dir_a}, B = {args.dir_b}", ""]
    for label, d in (("A", args.dir_a), ("B", args.dir_b)):
        m = Path(d) / "manifest.json"
        if m.exists():
            m = json.loads(m.read_text())
            lines.append(
                f"- {label}: commit {m.get('git_commit', '?')[:10]}{' (dirty)' if m.get('git_dirty') else ''}, "
                f"recorded {m.get('created', '?')}, {m.get('mode', '?')}, {m.get('total_wall_s', '?')} s"
            )
    lines += ["", "| item | field | result | max abs diff | max rel diff | note |", "|---|---|---|---|---|---|"]
    n_items_diff = n_fields_diff = n_fields = n_internal_diff = 0
    for name in names:
        if name not in names_a or name not in names_b:
            lines.append(f"| {name} | (item) | only in {'A' if name in names_a else 'B'} | | | |")
            n_items_diff += 1
            continue
        rows, exits = compare_items(args.dir_a, name, args.dir_b, name)
        data_rows = [r for r in rows if r[1] == "data"]
        n_fields += len(data_rows)
        bad = [r for r in data_rows if not r[2]]
        bad_internal = [r for r in rows if r[1] == "internal" and not r[2]]
        n_fields_diff += len(bad)
        n_internal_diff += len(bad_internal)
        n_items_diff += bool(bad)
        shown = rows if args.full else bad + bad_internal
        if not bad:
            lines.append(
                f"| {name} | all {len(data_rows)} fields | bitwise equal | | | {len(bad_internal)} internal differ |"
                if bad_internal
                else f"| {name} | all {len(data_rows)} fields | bitwise equal | | | |"
            )
        if exits is not None and bad:
            lines.append(
                f"| {name} | exits | counts {exits['n_a']} vs {exits['n_b']} | {_g(exits['max_dt'])} s | | "
                f"{exits['n_both']} in both ({exits['how']}), {exits['only_a']} only in A, "
                f"{exits['only_b']} only in B; max abs exit velocity diff {_g(exits['max_dv'])} m/s |"
            )
        for field, kind, equal, d, r, note in shown:
            if equal and not args.full:
                continue
            result = "bitwise equal" if equal else "DIFFERS" if kind == "data" else "differs (internal)"
            lines.append(f"| {name} | {field} | {result} | {_g(d)} | {_g(r)} | {note} |")
    lines.append("")
    if n_items_diff:
        lines.append(
            f"**{n_fields_diff} of {n_fields} fields differ, in {n_items_diff} of {len(names)} items**"
            + (f"; {n_internal_diff} internal fields differ (not counted)" if n_internal_diff else "")
        )
    else:
        lines.append(
            f"**all {len(names)} items bitwise equal ({n_fields} fields)**"
            + (f"; {n_internal_diff} internal fields differ (not counted)" if n_internal_diff else "")
        )
    print("\n".join(lines))
    return 1 if n_items_diff else 0


def cmd_consistency(args):
    names = set(item_names(args.dir))
    lines = [
        f"# golden consistency: single runs against the same case in the sweep ({args.dir})",
        "",
        "| precision | angle | seed | exits run / sweep | in both | only run / only sweep | "
        "max abs exit time diff (s) | S run / sweep | n_rebuilds run / sweep | fields bitwise equal |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    all_equal = True
    for p in PRECISIONS:
        for a in ANGLES:
            for s in SEEDS:
                run, sw = _case_name("run", p, a, s), _case_name("sweep", p, a, s)
                if run not in names or sw not in names:
                    lines.append(f"| {p} | {a:g} | {s} | (missing {run if run not in names else sw}) | | | | | | |")
                    all_equal = False
                    continue
                rows, ex = compare_items(args.dir, run, args.dir, sw)
                data = [r for r in rows if r[1] == "data"]
                n_eq = sum(r[2] for r in data)
                all_equal &= n_eq == len(data)
                _, sc_r, _, _, _ = load_item(args.dir, run)
                _, sc_s, _, _, _ = load_item(args.dir, sw)

                def v(sc, k):
                    x = sc.get(k, {}).get("value")
                    return f"{x:.6g}" if isinstance(x, float) else str(x)

                lines.append(
                    f"| {p} | {a:g} | {s} | {ex['n_a']} / {ex['n_b']} | {ex['n_both']} | "
                    f"{ex['only_a']} / {ex['only_b']} | {_g(ex['max_dt'])} | {v(sc_r, 'S')} / {v(sc_s, 'S')} | "
                    f"{v(sc_r, 'n_rebuilds')} / {v(sc_s, 'n_rebuilds')} | {n_eq} of {len(data)} |"
                )
    lines += [
        "",
        "Exits are matched by the particle's release time (unique within an inflow); max abs exit "
        "time diff is over the particles exiting in both.",
        "",
        "**every single run equals its sweep case bit for bit**"
        if all_equal
        else "**single runs and sweep cases differ** (see the table)",
    ]
    print("\n".join(lines))
    return 0


def cmd_spread(args):
    """Per precision and kind (single runs, sweep cases): mean and spread over the 4 cases of the
    scalars that chaos leaves to statistics, in two recordings: are their differences within the
    spread between cases?"""
    lines = [
        f"# golden spread: A = {args.dir_a}, B = {args.dir_b}",
        "",
        "Mean +- standard deviation over the 4 cases (2 angles x 2 seeds); |A - B| is the difference of "
        "the means, beside the standard error of that difference (sqrt(sd_A^2 + sd_B^2) / 2).",
        "",
        "| precision | kind | quantity | A | B | abs(A - B) | SE of the difference |",
        "|---|---|---|---|---|---|---|",
    ]
    for p in PRECISIONS:
        for kind in ("run", "sweep"):
            names = [_case_name(kind, p, a, s) for a in ANGLES for s in SEEDS]
            for q in ("n_exited", "S", "S_w", "mean exit time (s)"):
                vals = []
                for d in (args.dir_a, args.dir_b):
                    row = []
                    for name in names:
                        arrays, scalars, _, _, _ = load_item(d, name)
                        row.append(
                            float(np.mean(arrays["exit_time"]))
                            if q.startswith("mean exit")
                            else float(scalars[q]["value"])
                        )
                    vals.append(np.array(row))
                (ma, sa), (mb, sb) = ((v.mean(), v.std(ddof=1)) for v in vals)
                lines.append(
                    f"| {p} | {kind} | {q} | {ma:.4g} +- {sa:.2g} | {mb:.4g} +- {sb:.2g} | "
                    f"{abs(ma - mb):.2g} | {np.hypot(sa, sb) / 2:.2g} |"
                )
    print("\n".join(lines))
    return 0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("record", help="compute the fixed set and save it to OUTDIR")
    p.add_argument("outdir")
    p.add_argument("--only", nargs="+", metavar="SUBSTRING", help="only the jobs whose name contains one of these")
    p.add_argument("--in-process", action="store_true", help="run every job in this process (default: one each)")
    p = sub.add_parser("compare", help="bitwise comparison of two recordings; exit 1 if anything differs")
    p.add_argument("dir_a")
    p.add_argument("dir_b")
    p.add_argument("--full", action="store_true", help="one row per field, equal or not")
    p = sub.add_parser("consistency", help="single runs against the same cases in the sweep, per precision")
    p.add_argument("dir")
    p = sub.add_parser("spread", help="means and spreads of the runs' statistics in two recordings")
    p.add_argument("dir_a")
    p.add_argument("dir_b")
    p = sub.add_parser("_job")  # internal: one job in this process; prints its item names (JSON)
    p.add_argument("job")
    p.add_argument("outdir")
    sub.add_parser("_env")  # internal: the environment as JSON
    args = ap.parse_args(argv)
    if args.cmd in ("_job", "_env") or (args.cmd == "record" and args.in_process):
        import jaxchute

        jaxchute.configure()  # float64; reproducible mode where JAXCHUTE_REPRODUCIBLE=1
    if args.cmd == "_job":
        print(json.dumps(run_job(args.job, args.outdir)))
        return 0
    if args.cmd == "_env":
        print(json.dumps(environment()))
        return 0
    commands = {"record": cmd_record, "compare": cmd_compare, "consistency": cmd_consistency, "spread": cmd_spread}
    return commands[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())
