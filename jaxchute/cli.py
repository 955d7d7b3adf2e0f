"""The ``jaxchute`` command line (docs/interface.md).

    jaxchute run      [CONFIG] [--angle DEG] [--seed N] [--set K=V]... [--out FILE.h5]
    jaxchute sweep    [CONFIG] --angles 15,30,45,60 [--seeds 0,1,2,3] [--set K=V]... [--out FILE.h5]
    jaxchute optimise [CONFIG] [--init DEG] [--bounds LO,HI] [--steps K] [--seeds ...] [--out FILE.h5]
    jaxchute optimise [CONFIG] --params KEY[,KEY...] --bounds KEY=LO,HI... [--init KEY=VALUE]... [--steps K] ...
    jaxchute calibrate [CONFIG] --exits EXIT.csv [--inflow INSERT.csv] [--series VEL.csv] --angle DEG
                      --params KEY[,KEY...] [--bounds KEY=LO,HI]... [--steps N] [--seeds ...] [--out FILE.h5]
    jaxchute plot     FILE.h5 [--out DIR]
    jaxchute export-liggghts [CONFIG] [--angle DEG] [--seed N] [--set K=V]... [--pipe-segments N] --out DIR
    jaxchute validate [--out DIR] [--reference DIR]
    jaxchute fill     [CONFIG] [--angle DEG] [--seed N] [--set K=V]... [--out settled.h5]

A bad config (or a bad argument value, output path, replay file, or a case too big for this
machine's memory) is one line ``jaxchute: error: ...`` on stderr and exit status 2, before
anything heavy is imported: jax is imported only once a command has a valid config and is about
to simulate.

Exit status: 0 completed; 1 `validate` found a failing check; 2 bad input (nothing simulated,
nothing written), or a results file that appeared at the path during the run (the results kept
beside it: outputs.py); 3 a numerical fault in a run (the results file is written, the faulty run
marked completed = false with the fault in its message); 130 interrupted (Ctrl-C: no traceback,
an earlier results file of that name intact), 143 terminated (SIGTERM); both write a checkpoint
of a run, sweep, optimise or calibrate. An existing results file is never replaced unless
--overwrite is given, a file that appears during the run never (outputs.py), and two commands writing one path cannot
both run (the second refuses at its start).
"""

from __future__ import annotations

import argparse
import errno
import json
import math
import os
import shlex
import sys
import tempfile
import time
from collections.abc import Sequence
from contextlib import ExitStack

try:  # Python 3.11+
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib
from pathlib import Path

from jaxchute import interrupts
from jaxchute.config import ConfigError, distinct, load_config, refuse_angles, refuse_fill, refuse_periodic, replace
from jaxchute.footprint import check_memory
from jaxchute.outputs import Output, OutputError, PathLock

PROG = "jaxchute"
EXIT_OK, EXIT_BAD_INPUT, EXIT_FAULT = 0, 2, 3
EXIT_INTERRUPTED, EXIT_TERMINATED = interrupts.EXIT_SIGINT, interrupts.EXIT_SIGTERM  # 130, 143


class UsageError(Exception):
    """A bad command-line value that is not a config key (reported like a ConfigError)."""


# --------------------------------------------------------------------------------------------
# Argument types.
# --------------------------------------------------------------------------------------------


def _list_of(convert, what: str):
    def parse(text: str):
        items = [x.strip() for x in text.split(",")]
        if not any(items):
            raise argparse.ArgumentTypeError(f"{text!r}: expected at least one of {what}")
        if not all(items):
            raise argparse.ArgumentTypeError(f"{text!r} has an empty entry; allowed: a comma-separated list of {what}")
        try:
            return [convert(x) for x in items]
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of {what}") from None

    return parse


_angles = _list_of(float, "angles in degrees, e.g. 15,30,45,60")
_seeds = _list_of(int, "integer seeds, e.g. 0,1,2,3")


def _bounds(text: str) -> tuple[float, float]:
    values = _list_of(float, "two angles LO,HI")(text)
    if len(values) != 2 or not values[0] < values[1]:
        raise argparse.ArgumentTypeError(f"{text!r}: expected LO,HI with LO < HI, e.g. 15,60")
    return values[0], values[1]


def _angle_or_key_bounds(text: str):
    """optimise's --bounds: (None, (LO, HI)) of the angle, or (KEY, (LO, HI)) of a --params key."""
    return _key_bounds(text) if "=" in text else (None, _bounds(text))


def _angle_or_key_value(text: str):
    """optimise's --init: (None, DEG) of the angle, or (KEY, VALUE) of a --params key."""
    key, sep, rest = text.partition("=")
    try:
        if not sep:
            return None, float(text)
        if not key.strip():
            raise ValueError
        return key.strip(), float(rest)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected DEG (the angle) or, with --params, KEY=VALUE, e.g. wall.friction=0.3"
        ) from None


class _AngleOrKey(argparse.Action):
    """Store a plain value (the angle-only form) in `dest`, append a KEY=... one to `dest`_by_key."""

    def __call__(self, parser, namespace, values, option_string=None):
        key, value = values
        if key is None:
            setattr(namespace, self.dest, value)
        else:
            name = f"{self.dest}_by_key"
            setattr(namespace, name, [*(getattr(namespace, name, None) or []), (key, value)])


def _key_bounds(text: str) -> tuple[str, tuple[float, float]]:
    key, sep, rest = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"{text!r}: expected KEY=LO,HI, e.g. wall.friction=0.05,0.8")
    values = _list_of(float, "two numbers LO,HI")(rest)
    if len(values) != 2 or not values[0] < values[1]:
        raise argparse.ArgumentTypeError(f"{text!r}: expected KEY=LO,HI with LO < HI, e.g. wall.friction=0.05,0.8")
    return key.strip(), (values[0], values[1])


_keys = _list_of(str, "config keys, e.g. wall.friction,material.restitution")


def _key_values(text: str) -> tuple[str, list[float]]:
    """sweep's --over: (KEY, [V1, V2, ...])."""
    key, sep, rest = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"{text!r}: expected KEY=V1,V2,..., e.g. mesh_motion.rpm=10,20,40")
    return key.strip(), _list_of(float, "numbers V1,V2,...")(rest)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected an integer >= 1")
    return value


# --------------------------------------------------------------------------------------------
# The parser.
# --------------------------------------------------------------------------------------------


class _Parser(argparse.ArgumentParser):
    """argparse with its errors as one line ``jaxchute: error: ...`` (exit 2), no usage block."""

    def error(self, message):
        hint = f"; see {self.prog} --help"
        self.exit(EXIT_BAD_INPUT, f"{PROG}: error: {' '.join(message.split())}{hint}\n")


_OPTIONS = {
    "config": dict(
        nargs="?", metavar="CONFIG", help="a TOML case (default: the packaged paper case, configs/paper.toml)"
    ),
    "--set": dict(
        dest="overrides",
        action="append",
        default=[],
        metavar="K=V",
        help="override a config key, value in TOML syntax (repeatable), e.g. "
        '--set insertion.n_particles=500 --set run.precision="float64"',
    ),
    "--angle": dict(type=float, metavar="DEG", help="chute angle (default chute.angle_deg)"),
    "--seed": dict(type=int, metavar="N", help="insertion seed (default insertion.seed)"),
    "--seeds": dict(type=_seeds, default=None, metavar="S,T,...", help="insertion seeds (default insertion.seed)"),
    "--steps": dict(type=_positive_int, default=10, metavar="K", help="optimiser iterations (default %(default)s)"),
    "--out": dict(metavar="FILE.h5", help="results file (default %(default)s)"),
    "--overwrite": dict(
        action="store_true", help="replace FILE.h5 if it exists (without it an existing file is refused: exit 2)"
    ),
}
"""The options that several commands take, declared once; a command may change a field (its
default, help, ...) where its meaning differs."""


def _add(p: argparse.ArgumentParser, name: str, **changes) -> None:
    """Add the shared option `name` (:data:`_OPTIONS`) to `p`, with `changes` to its fields."""
    p.add_argument(name, **{**_OPTIONS[name], **changes})


def _add_case(p: argparse.ArgumentParser) -> None:
    """The case: CONFIG and its --set overrides."""
    _add(p, "config")
    _add(p, "--set")


def _add_results(p: argparse.ArgumentParser, default: str | None, **changes) -> None:
    """--out FILE.h5 (default `default`) and --overwrite."""
    _add(p, "--out", default=default, **changes)
    _add(p, "--overwrite")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog=PROG,
        epilog="exit status: 0 completed, 1 validate found a failing check, 2 bad input (nothing "
        "run) or a results file that appeared during the run (results kept beside it), 3 a numerical "
        "fault (results written, run marked incomplete), 130 interrupted, 143 terminated (SIGTERM)",
        description="Differentiable DEM of granular flow down a half-pipe chute.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("run", help="simulate one case", description="Simulate one case.")
    _add_case(p)
    _add(p, "--angle")
    _add(p, "--seed")
    _add_results(p, "jaxchute_run.h5")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser(
        "fill",
        help="fill a region and settle it: the start of later runs",
        description="Pack [fill]'s region with the mixture (random sequential addition, as LIGGGHTS's "
        "insert/pack), settle it under gravity until its mean kinetic energy per particle is below "
        "fill.settle_ke (or for fill.settle_max_time), and write the settled state (/settled, with the "
        "case's config hash). A run whose fill.state names the file starts from it.",
    )
    _add_case(p)
    _add(p, "--angle")
    _add(p, "--seed")
    _add_results(p, "settled.h5", help="the settled state's file (default %(default)s)")
    p.set_defaults(func=cmd_fill)

    p = sub.add_parser(
        "sweep",
        help="simulate a grid of angles and seeds",
        description="Simulate every angle with every seed; print the S table.",
    )
    _add_case(p)
    p.add_argument(
        "--angles",
        type=_angles,
        default=None,
        metavar="A,B,...",
        help="angles in degrees (default 15,30,45,60)",
    )
    p.add_argument(
        "--over",
        type=_key_values,
        default=None,
        metavar="KEY=V1,V2,...",
        help="instead of --angles, the values of one key a run takes per case (those of optimise --params, "
        "e.g. mesh_motion.rpm=10,20,40 or wall.friction=0.2,0.4), at the config's angle",
    )
    _add(p, "--seeds")
    _add_results(p, "jaxchute_sweep.h5")
    p.add_argument("--figures", default=None, metavar="DIR", help="also draw the figures of `jaxchute plot` into DIR")
    p.add_argument(
        "--batch-size",
        type=_positive_int,
        default=None,
        metavar="B",
        help="B slots in the vmapped batch, each running one case at a time (default: as many "
        "per CPU device as hold 2000 particles; on other devices as many as fit in memory)",
    )
    p.add_argument(
        "--distributed",
        action="store_true",
        help="one of several processes (jax.distributed; JAXCHUTE_COORDINATOR, "
        "JAXCHUTE_NUM_PROCESSES, JAXCHUTE_PROCESS_ID or the cluster's own detection): "
        "each runs its share of the cases, process 0 merges the results",
    )
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser(
        "optimise",
        aliases=["optimize"],
        help="find the angle (or the design, --params) that minimises S_w",
        description="Projected Adam on the chute angle, or with --params on several config keys, "
        "minimising [optimise] objective (default S_w, plus penalties above [optimise] "
        "max_exit_speed and below min_throughput), its derivative from [optimise] estimator "
        "(default: smoothed, antithetic perturbations as one vmapped sweep per iteration; "
        "with --params always smoothed). Writes every run and /optimisation.",
    )
    _add_case(p)
    p.add_argument(
        "--params",
        type=_keys,
        default=None,
        metavar="KEY[,KEY...]",
        help="config keys to optimise together, e.g. chute.angle_deg,wall.friction,insertion.velocity.z,"
        "insertion.mass_rate (each needs --bounds KEY=LO,HI)",
    )
    p.add_argument(
        "--init",
        type=_angle_or_key_value,
        action=_AngleOrKey,
        default=None,
        metavar="DEG | KEY=VALUE",
        help="starting angle (default chute.angle_deg); with --params a key's start (repeatable; default the "
        "config's value)",
    )
    p.add_argument(
        "--bounds",
        type=_angle_or_key_bounds,
        action=_AngleOrKey,
        default=None,
        metavar="LO,HI | KEY=LO,HI",
        help="angle bounds in degrees (default 15,60); with --params a key's bounds (repeatable, one per key)",
    )
    _add(p, "--steps")
    _add(p, "--seeds", help="seeds averaged in the objective (default insertion.seed)")
    _add_results(p, "jaxchute_optimise.h5")
    p.set_defaults(func=cmd_optimise, bounds_by_key=None, init_by_key=None)

    p = sub.add_parser(
        "calibrate",
        help="fit material parameters to observed exits",
        description="Fit material parameters (--params) to observed exit times (LIGGGHTS's exit_*.csv "
        "layout): projected Adam on the energy distance between the simulated and observed exit-time "
        "distributions per species (plus the mean-velocity series with --series), its gradient from the "
        "smoothed estimator (antithetic perturbations of the parameters, common seeds, one vmapped "
        "batch per iteration). Writes /calibration, the runs at the fitted values and a figure "
        "calibration_FILE.png beside FILE.h5.",
    )
    _add_case(p)
    p.add_argument("--exits", required=True, metavar="EXIT.csv", help="observed exits: t_exit_s, id, diameter_m")
    p.add_argument(
        "--inflow", default=None, metavar="INSERT.csv", help="observed inflow to replay (insertion.replay; one seed)"
    )
    p.add_argument("--series", default=None, metavar="VEL.csv", help="observed mean-velocity series: t_s, vz_m_s")
    _add(p, "--angle", required=True, help="chute angle of the observations")
    p.add_argument(
        "--params", type=_keys, required=True, metavar="KEY[,KEY...]", help="config keys to fit, e.g. wall.friction"
    )
    p.add_argument(
        "--bounds",
        type=_key_bounds,
        action="append",
        default=[],
        metavar="KEY=LO,HI",
        help="bounds of a fitted key (repeatable; default per key, see docs/interface.md)",
    )
    _add(p, "--steps", metavar="N")
    p.add_argument(
        "--pairs",
        type=_positive_int,
        default=2,
        metavar="N",
        help="antithetic pairs of perturbed parameters per seed and iteration (default %(default)s; the last "
        "iteration also runs the iterate itself and one pair more, for the standard errors)",
    )
    _add(p, "--seeds", help="seeds of the simulations (default 0,1)")
    _add_results(p, "jaxchute_calibrate.h5")
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser(
        "plot",
        help="the paper's figures from results files",
        description="Draw the paper's figures (PNG) from one or more results files; "
        "runs are grouped by angle, seeds averaged. Prints the files "
        "written, one per line.",
    )
    p.add_argument("files", nargs="+", metavar="FILE.h5", help="results files written by jaxchute")
    _add(
        p,
        "--out",
        default=None,
        metavar="DIR",
        help="figure directory (default: the first FILE's name without .h5, plus _plots)",
    )
    p.add_argument(
        "--time",
        dest="snapshot_time",
        type=float,
        default=None,
        metavar="T",
        help="time (s) of the particle picture, where the file holds snapshots "
        "(default: the snapshot with the most particles)",
    )
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser(
        "export-liggghts",
        help="write a case as a LIGGGHTS deck",
        description="Write one case as a LIGGGHTS 3.8 input deck.",
    )
    _add_case(p)
    _add(p, "--angle")
    _add(p, "--seed")
    p.add_argument(
        "--pipe-segments",
        type=int,
        metavar="N",
        help="facets around the half-pipe's semicircle, even (default: jaxchute.liggghts.pipe_segments, "
        "192 for the paper case)",
    )
    _add(p, "--out", required=True, metavar="DIR", help="deck directory")
    p.set_defaults(func=cmd_export_liggghts)

    p = sub.add_parser(
        "export-lammps",
        help="write a periodic chute as a LAMMPS deck",
        description="Write a periodic chute ([periodic]) as a LAMMPS deck of its GRANULAR package (in.periodic, "
        "data.periodic): the same bed, floor and Hertz-Mindlin law (jaxchute/lammps.py).",
    )
    _add_case(p)
    _add(p, "--angle")
    _add(p, "--seed", help="the bed's seed (default insertion.seed)")
    _add(p, "--out", required=True, metavar="DIR", help="deck directory")
    p.add_argument(
        "--start", metavar="FILE.h5", help="start from the bed a periodic run ended with (its /periodic/final)"
    )
    p.add_argument("--dump-every", type=int, default=0, metavar="N", help="dump the flow every N steps (0: none)")
    p.set_defaults(func=cmd_export_lammps)

    p = sub.add_parser(
        "resume",
        help="go on with an interrupted run, sweep, optimise or calibrate from its checkpoint",
        description="Go on with the run, sweep, optimise or calibrate that wrote CHECKPOINT from where it "
        "stopped, and write its results file; the results equal those of a run that never stopped.",
    )
    p.add_argument("checkpoint", metavar="FILE.h5.checkpoint")
    _add_results(p, None, help="results file (default: beside the checkpoint, FILE.h5 of FILE.h5.checkpoint)")
    p.set_defaults(func=cmd_resume)

    p = sub.add_parser(
        "validate",
        help="the physics checks of physics.md, as a table",
        description="Run the physics checks of docs/physics.md (head-on collisions, a "
        "sphere on an incline) against theory and LIGGGHTS; print a "
        "markdown table. Exit status 0 if every check passes, 1 if not.",
    )
    _add(p, "--out", default=None, metavar="DIR", help="also write DIR/validation.md and DIR/validation.csv")
    p.add_argument(
        "--reference",
        default=None,
        metavar="DIR",
        help="LIGGGHTS's results (collision.csv, incline.csv); default: "
        "tests/data/liggghts of the source checkout or of the current directory",
    )
    p.add_argument("--quick", action="store_true", help=argparse.SUPPRESS)  # the tests' short path
    p.set_defaults(func=cmd_validate)
    return parser


# --------------------------------------------------------------------------------------------
# Commands.
# --------------------------------------------------------------------------------------------


def _case_overrides(args) -> list[str]:
    """--set values, then --angle and --seed (which win)."""
    overrides = list(getattr(args, "overrides", []) or [])
    if getattr(args, "angle", None) is not None:
        overrides.append(f"chute.angle_deg={args.angle!r}")
    if getattr(args, "seed", None) is not None:
        overrides.append(f"insertion.seed={args.seed}")
    return overrides


# --------------------------------------------------------------------------------------------
# Checks before anything runs: output paths, the case's memory, a replay file.
# --------------------------------------------------------------------------------------------


def _existing_ancestor(flag: str, path: str) -> Path:
    """The nearest existing directory above `path`; refused where that is a file."""
    here = Path(os.path.abspath(path)).parent
    while not here.exists():
        here = here.parent
    if not here.is_dir():
        raise UsageError(f"{flag} {path} lies under the file {here}; allowed: a path in a directory")
    return here


def _probe_writable(flag: str, path: str, directory: Path) -> None:
    """Create and remove a file in `directory`: the honest test that a result can be written
    there (os.access says yes to root in /proc or on a read-only mount)."""
    try:
        fd, probe = tempfile.mkstemp(prefix=".jaxchute-probe.", dir=directory)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        reason = e.strerror or type(e).__name__
        raise UsageError(
            f"{flag} {path}: cannot write in {directory} ({reason}); allowed: a path in a writable directory"
        ) from None


def _check_out_file(path: str, overwrite: bool = False, flag: str = "--out") -> None:
    """A results file can be written at `path`: not a directory, in an existing writable
    directory, not under a file, and not an existing file unless `overwrite`."""
    if not path.strip():
        raise UsageError(f"{flag} {path!r} is empty; allowed: a file name such as run.h5")
    if os.path.isdir(path):
        raise UsageError(f"{flag} {path} is a directory; allowed: a file name such as run.h5")
    parent = os.path.dirname(os.path.abspath(path))
    ancestor = _existing_ancestor(flag, path)
    if str(ancestor) != parent:
        raise UsageError(
            f"{flag} {path}: the directory {parent} does not exist; allowed: a file in an existing directory"
        )
    if os.path.lexists(path):
        if not os.path.isfile(path):
            raise UsageError(f"{flag} {path} exists and is not a regular file; allowed: a new file name")
        if not overwrite:
            raise UsageError(f"{flag} {path} exists; allowed: a new file name, or --overwrite to replace it")
    _probe_writable(flag, path, ancestor)


def _claim_out(args, path: str, overwrite: bool = False, flag: str = "--out") -> Output:
    """`_check_out_file`, then the claim on `path` for the whole command (outputs.Output: its
    lock, and what is there now): the results move onto it only if that is still there."""
    _check_out_file(path, overwrite, flag)
    return args.claims.enter_context(_claimed(lambda: Output(path, overwrite, flag)))


def _claimed(claim):
    """`claim()`, its OutputError as a UsageError (one line, exit status 2)."""
    try:
        return claim()
    except OutputError as e:
        raise UsageError(str(e)) from None


def _check_out_dir(flag: str, path: str) -> None:
    """A directory that exists or can be created at `path`, writable."""
    if not path.strip():
        raise UsageError(f"{flag} {path!r} is empty; allowed: a directory (created if missing)")
    if os.path.exists(path) and not os.path.isdir(path):
        raise UsageError(f"{flag} {path} is a file; allowed: a directory (created if missing)")
    _probe_writable(flag, path, Path(path) if os.path.isdir(path) else _existing_ancestor(flag, path))


def _check_case(cfg, optimise: bool = False) -> None:
    """What the config alone cannot say: the case fits in memory, its replay file is sound."""
    check_memory(cfg, optimise=optimise)
    if cfg.insertion.replay:
        from jaxchute.insertion import read_replay  # numpy only

        read_replay(cfg)


def _faulted(results) -> bool:
    """A run that stopped on a numerical fault (NaN, blow-up): exit status 3."""
    extra = getattr(results, "extra_attrs", None) or {}
    if "fault" in extra:
        return bool(extra["fault"])
    return str(getattr(results, "message", "")).startswith("run stopped:")


def _fault_status(results_list) -> int:
    faulted = [r for r in results_list if _faulted(r)]
    for r in faulted:
        print(f"{PROG}: numerical fault at angle {_fmt(r.angle_deg)} seed {r.seed}: {r.message}", file=sys.stderr)
    return EXIT_FAULT if faulted else EXIT_OK


def _fmt(x) -> str:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return str(x)
    return "nan" if math.isnan(v) else f"{v:.4g}"


def _summary(results, cfg, out: str) -> str:
    from jaxchute.observables import stored  # numpy: already loaded by config

    n_in, n_ex, n_lost = int(results.n_inserted), int(results.n_exited), int(results.n_lost)
    where = (
        f"gravity {list(cfg.gravity.vector)} m/s^2" if cfg.gravity.vector else f"angle {_fmt(cfg.chute.angle_deg)} deg"
    )
    lines = [
        f"{where}, seed {cfg.insertion.seed}",
        f"particles: inserted {n_in}, exited {n_ex}, lost {n_lost}, still in the chute {n_in - n_ex - n_lost}",
        ", ".join(f"{o.symbol} = {_fmt(getattr(results, o.name, math.nan))}" for o in stored()),
    ]
    box = getattr(results, "collection", None)
    if box:  # the experiment: where the beads rest
        import numpy as np  # loaded with the config already

        counts = " ".join(str(int(c)) for c in np.asarray(box["counts"]).sum(axis=1))
        lines[1] = f"beads: inserted {n_in}, exited {n_ex}, lost {n_lost}, in the box {box['n_collected']}"
        lines.append(
            f"S_expt (Eq. 1) = {_fmt(results.extra_attrs['segregation_intensity_expt'])}; "
            f"beads per partition ({box['direction']} the flow): {counts}"
        )
    message = getattr(results, "message", "")
    if message:
        lines.append(str(message))
    lines.append(f"wrote {out}")
    return "\n".join(lines)


def cmd_run(args, argv: Sequence[str]) -> int:
    cfg = load_config(args.config, _case_overrides(args))
    output = _claim_out(args, args.out, args.overwrite)
    _check_checkpoint_path(args.out + CHECKPOINT_SUFFIX, args.overwrite)
    _check_case(cfg)
    _start_jax()
    if cfg.periodic.enabled:
        return _run_periodic(cfg, output, _command_line(argv))
    from jaxchute.engine import simulate  # imports jax: only now

    meta = {
        "command": "run",
        "cases": [(cfg.chute.angle_deg, cfg.insertion.seed)],
        "out": args.out,
        "command_line": _command_line(argv),
    }
    fill = {}
    if cfg.fill.enabled:
        from jaxchute.driver import SimulationFault

        try:
            (fill["settled"],) = _settled_fills(cfg, args, meta["cases"], meta["command_line"])
        except SimulationFault as e:
            print(f"{PROG}: numerical fault: {e} (nothing written)", file=sys.stderr)
            return EXIT_FAULT
    checkpoint = _checkpointer(cfg, args.out, meta)
    with _ResumeHint(checkpoint):
        results = simulate(
            cfg,
            angle_deg=cfg.chute.angle_deg,
            seed=cfg.insertion.seed,
            progress=True,
            checkpoint=checkpoint,
            remember=True,
            compile_ahead=True,
            **fill,
        )
    return _finish_run(results, cfg, output, meta["command_line"], checkpoint)


def cmd_fill(args, argv: Sequence[str]) -> int:
    cfg = load_config(args.config, _case_overrides(args))
    if not cfg.fill.enabled:
        raise ConfigError("fill.enabled = false: nothing to fill; allowed: a config with [fill] enabled = true")
    output = _claim_out(args, args.out, args.overwrite)
    _check_case(cfg)
    _start_jax()
    from jaxchute import filling
    from jaxchute.driver import SimulationFault
    from jaxchute.engine import case_config

    case = case_config(cfg, cfg.chute.angle_deg, cfg.insertion.seed)
    try:
        settled = filling.settle(case, progress=True)
    except SimulationFault as e:
        print(f"{PROG}: numerical fault: {e} (nothing written)", file=sys.stderr)
        return EXIT_FAULT
    filling.write_state(output.path, settled, case, _command_line(argv), output=output)
    print(_fill_summary(settled, case, output.path))
    return EXIT_OK


def _settled_fills(cfg, args, cases, command, n_slots=1):
    """The settled fills the (angle, seed) `cases` of a `run` or `sweep` start from
    (filling.settled_states: read from fill.state; the others settled in one batch and added to
    it, claimed as --out is), with a line on stderr for each."""
    from jaxchute import filling
    from jaxchute.model import case_config

    output = None
    path = cfg.fill.state
    if path:
        groups = filling.read_groups(path)
        if any(filling.config_hash(case_config(cfg, a, s)) not in groups for a, s in cases):  # it will be written
            output = _claim_out(args, path, overwrite=True, flag="fill.state")
    settled, read = filling.settled_states(cfg, cases, True, command, output, n_slots=n_slots)
    for (a, s), st, was_read in zip(cases, settled, read):
        what = f"starts from the settled fill in {path}" if was_read else _fill_summary(st, cfg, path)
        print(f"{PROG}: {_fmt(a)} deg seed {s}: {what}".replace("\n", "; "), file=sys.stderr)
    return settled


def _fill_summary(settled, cfg, out) -> str:
    """What `fill` (or a run that filled) prints: the packing, the settle, the file."""
    info = settled.info
    rest = (
        f"at rest after {_fmt(info['time_s'])} s"
        if info["at_rest"]
        else f"NOT at rest at fill.settle_max_time = {_fmt(cfg.fill.settle_max_time)} s"
    )
    return (
        f"fill: {len(settled.inflow)} particles packed at a solid fraction of {info['packed_solid_fraction']:.3f} "
        f"({cfg.fill.region}), lost {info['n_lost']}\n"
        f"settle: {rest}, mean kinetic energy {info['kinetic_energy']:.3g} J per particle "
        f"(fill.settle_ke = {_fmt(cfg.fill.settle_ke)} J)\n"
        + (f"wrote {out}" if out else 'not saved (fill.state = "")')
    )


def _run_periodic(cfg, output, command) -> int:
    """`run` of a periodic chute ([periodic]): /periodic in the results file, a summary."""
    import numpy as np

    from jaxchute import periodic

    results, _ = periodic.simulate(cfg, progress=True, remember=True)
    out = output.path
    periodic.write(out, results, command, output=output)
    s, steady = results.series, results.steady
    flowing = steady["solid_fraction"] > 0.1  # the bed's bins
    print(
        f"periodic chute at {_fmt(results.angle_deg)} deg, seed {results.seed}: {results.n_particles} particles "
        f"on {results.n_base} base spheres, lost {results.n_lost}\n"
        f"at t = {_fmt(s['time'][-1])} s: flux {_fmt(s['flux'][-1])} kg/s, mean velocity along the flow "
        f"{_fmt(s['velocity_mean'][-1][2])} m/s, segregation index {_fmt(s['segregation_index'][-1])}\n"
        f"steady profiles (from t = {_fmt(steady['from_time'])} s): bed {int(flowing.sum())} bins deep, "
        f"surface velocity {_fmt(np.nanmax(steady['velocity'][:, 2]))} m/s\n"
        f"results: {out} (/periodic)"
    )
    if not results.completed:
        print(f"{PROG}: numerical fault: {results.message}", file=sys.stderr)
        return EXIT_FAULT
    return EXIT_OK


def _finish_run(results, cfg, output, command, checkpoint) -> int:
    from jaxchute.results import write_results

    write_results(output.path, [results], command=command, output=output)
    if checkpoint is not None:
        checkpoint.done()
    print(_summary(results, cfg, output.path))
    return _fault_status([results])


CHECKPOINT_SUFFIX = ".checkpoint"


def _check_checkpoint_path(path: str, overwrite: bool) -> None:
    """A run's checkpoint FILE.h5.checkpoint: an earlier interrupted run's is not replaced
    unless `overwrite` (it holds that run's work)."""
    if os.path.lexists(path) and not overwrite:
        raise UsageError(
            f"{path} exists (the checkpoint of an interrupted run); allowed: `{PROG} resume {path}`, "
            "or --overwrite to start again"
        )


def _checkpointer(cfg, out, meta):
    """The Checkpointer of a run or sweep writing `out`: FILE.h5.checkpoint every
    run.checkpoint_every s of wall time (0: none on a timer) and on Ctrl-C or SIGTERM, with the
    devices and mode of this process (so that `resume` keeps them). Call it once jax is set up."""
    import jax

    from jaxchute.checkpoint import Checkpointer
    from jaxchute.config import config_to_toml
    from jaxchute.runtime import reproducible_mode

    path = out + CHECKPOINT_SUFFIX
    meta = {
        **meta,
        "config_toml": config_to_toml(cfg),
        "devices": {"platform": jax.devices()[0].platform, "count": len(jax.local_devices())},
        "reproducible": reproducible_mode(),
    }
    return Checkpointer(path, cfg.run.checkpoint_every, meta)


class _ResumeHint:
    """On Ctrl-C or SIGTERM: say where the checkpoint the driver wrote is, and how to go on."""

    def __init__(self, checkpoint):
        self.checkpoint = checkpoint

    def __enter__(self):
        return self

    def __exit__(self, kind, value, traceback):
        interrupted = kind is not None and issubclass(kind, KeyboardInterrupt)
        if interrupted and self.checkpoint is not None and self.checkpoint.path.exists():
            what = "terminated (SIGTERM)" if issubclass(kind, interrupts.Terminated) else "interrupted"
            print(
                f"{PROG}: {what}; what was computed is in the checkpoint {self.checkpoint.path}: "
                f"go on with `{PROG} resume {self.checkpoint.path}`",
                file=sys.stderr,
            )
        return False


def _results_of_checkpoint(path: str) -> str:
    """Where `resume` writes by default: beside the checkpoint, FILE.h5 of FILE.h5.checkpoint."""
    if not path.endswith(CHECKPOINT_SUFFIX) or path.endswith("/" + CHECKPOINT_SUFFIX) or path == CHECKPOINT_SUFFIX:
        raise UsageError(
            f"{path}: its name does not end in {CHECKPOINT_SUFFIX}, so the results file's name is not known; "
            "allowed: --out FILE.h5"
        )
    return path[: -len(CHECKPOINT_SUFFIX)]


def _check_replaceable(path: str) -> None:
    """The checkpoint can be rewritten and removed by the resumed run (its folder writable, the
    file not immutable): checked before the run, not at its first save."""
    folder = Path(os.path.abspath(path)).parent
    _probe_writable("the checkpoint", path, folder)
    probe = folder / f".{Path(path).name}.{os.getpid()}.probe"
    try:
        os.link(path, probe)  # refused for an immutable or append-only file
    except OSError as e:
        if e.errno in (errno.EPERM, errno.EACCES, errno.EROFS):
            raise UsageError(
                f"the checkpoint {path} cannot be replaced ({e.strerror}); allowed: a checkpoint the resumed "
                "run may rewrite and remove (not immutable, in a writable folder)"
            ) from None
        return  # no hard links on this file system: the folder's probe is what can be known
    os.unlink(probe)


def _resume_settings(meta, path) -> dict:
    """runtime.configure's settings that keep the devices and the mode of the checkpoint's run;
    a UsageError before jax starts where this environment forbids them."""
    from jaxchute.runtime import CPU_DEVICES_XLA_FLAG, REPRODUCIBLE_XLA_FLAG

    devices, reproducible = meta["devices"], bool(meta["reproducible"])
    flags = os.environ.get("XLA_FLAGS", "")
    if reproducible is False and REPRODUCIBLE_XLA_FLAG in flags:
        raise UsageError(
            f"{path}: its run was not in reproducible mode, and XLA_FLAGS here set {REPRODUCIBLE_XLA_FLAG}; "
            "allowed: XLA_FLAGS without it"
        )
    settings = {"reproducible": reproducible}
    if devices["platform"] == "cpu":
        count = int(devices["count"])
        given = [f for f in flags.split() if f.startswith(CPU_DEVICES_XLA_FLAG + "=")]
        if given and given[-1] != f"{CPU_DEVICES_XLA_FLAG}={count}":
            raise UsageError(
                f"{path}: its run had {count} CPU device(s), and XLA_FLAGS here set {given[-1]}; allowed: "
                f"XLA_FLAGS without it, or with {CPU_DEVICES_XLA_FLAG}={count}"
            )
        settings["cpu_devices"] = count
    return settings


def _check_devices(meta, path) -> None:
    """Once jax is started: the devices and the mode are those of the checkpoint's run."""
    import jax

    from jaxchute.runtime import reproducible_mode

    want = meta["devices"]
    have = {"platform": jax.devices()[0].platform, "count": len(jax.local_devices())}
    if (have["platform"], have["count"]) != (want["platform"], int(want["count"])):
        raise UsageError(
            f"{path}: its run had {want['count']} {want['platform']} device(s), this process has {have['count']} "
            f"{have['platform']} device(s), and the results would differ; allowed: resume it where its run ran"
        )
    if reproducible_mode() != bool(meta["reproducible"]):
        raise UsageError(f"{path}: reproducible mode cannot be set as its run had it; allowed: resume it elsewhere")


def cmd_resume(args, argv) -> int:
    """Go on with the run, sweep, optimisation or calibration of a checkpoint from where it
    stopped, on the devices and in the mode it ran; write its results beside the checkpoint (or
    at --out)."""
    from jaxchute.checkpoint import Checkpointer, CheckpointError, read
    from jaxchute.config import config_from_dict

    path = args.checkpoint
    try:
        saved = read(path)
    except CheckpointError as e:
        raise UsageError(str(e)) from None
    meta = saved.meta
    if meta["command"] not in ("run", "sweep", "optimise", "calibrate"):
        raise UsageError(
            f"{path}: a checkpoint of `{meta['command']}`; allowed: `run`, `sweep`, `optimise` or `calibrate`"
        )
    try:
        cfg = config_from_dict(tomllib.loads(meta["config_toml"]))
    except (tomllib.TOMLDecodeError, ConfigError) as e:
        raise UsageError(f"{path}: its config is not one this jaxchute reads ({_one_line(e)})") from None
    # every output before anything runs: the results, the figures, the checkpoint itself
    out = args.out if args.out is not None else _results_of_checkpoint(path)
    args.claims.enter_context(_claimed(lambda: PathLock(path, "the checkpoint")))
    output = _claim_out(args, out, args.overwrite, "--out" if args.out is not None else "the results file")
    figures = meta.get("figures")
    if figures is not None:
        _check_out_dir("the sweep's --figures", figures)
    _check_replaceable(path)
    _start_jax(**_resume_settings(meta, path))
    _check_devices(meta, path)
    try:
        state = saved.state()
    except CheckpointError as e:
        raise UsageError(str(e)) from None
    checkpoint = Checkpointer(path, cfg.run.checkpoint_every, meta)
    devices = meta["devices"]
    print(
        f"{PROG} resume: {meta['command_line']} (on {devices['count']} {devices['platform']} device(s)"
        f"{', reproducible mode' if meta['reproducible'] else ''}), results to {out}",
        file=sys.stderr,
        flush=True,
    )
    with _ResumeHint(checkpoint):
        if meta["command"] == "run":
            from jaxchute.engine import simulate

            ((angle, seed),) = meta["cases"]
            results = simulate(cfg, angle_deg=angle, seed=seed, progress=True, checkpoint=checkpoint, resume=state)
            return _finish_run(results, cfg, output, meta["command_line"], checkpoint)
        if meta["command"] == "optimise" and "params" in meta:
            from jaxchute.optimise import optimise_design

            bounds = {k: tuple(b) for k, b in meta["bounds"].items()}
            design = optimise_design(
                cfg,
                meta["params"],
                bounds,
                meta["init"],
                meta["steps"],
                meta["seeds"],
                progress=True,
                checkpoint=checkpoint,
                resume=state,
            )
            return _finish_design(design, output, meta["command_line"], checkpoint)
        if meta["command"] == "optimise":
            from jaxchute.optimise import optimise

            bounds, steps, seeds = tuple(meta["bounds"]), meta["steps"], meta["seeds"]
            (history,) = optimise(
                cfg, [meta["init"]], bounds, steps, seeds, progress=True, checkpoint=checkpoint, resume=state
            )
            return _finish_optimise(history, output, meta["command_line"], checkpoint)
        if meta["command"] == "calibrate":
            from jaxchute import calibrate as cal

            bounds = {k: tuple(b) for k, b in meta["bounds"].items()}
            fit = cal.calibrate(
                cfg,
                state["observed"],
                meta["params"],
                bounds,
                meta["steps"],
                meta["seeds"],
                n_pairs=meta.get("pairs", 2),
                progress=True,
                checkpoint=checkpoint,
                resume=state,
            )
            return _finish_calibrate(fit, meta["seeds"], output, meta["command_line"], checkpoint)
        if "over" in meta:  # sweep --over KEY=values
            from jaxchute.sweep import run_variants

            key, values = meta["over"]
            variants = _variants(cfg, key, values, meta["seeds"])
            results = run_variants(
                cfg,
                variants,
                progress=True,
                batch_size=meta["n_slots"],
                label=f"sweep over {key}",
                checkpoint=checkpoint,
                resume=state,
            )
            return _finish_over(results, variants, key, output, meta["command_line"], checkpoint)
        from jaxchute.sweep import run_cases

        cases = [tuple(c) for c in meta["cases"]]
        results = run_cases(cfg, cases, progress=True, batch_size=meta["n_slots"], checkpoint=checkpoint, resume=state)
    return _finish_sweep(results, output, figures, meta["command_line"], checkpoint)


def _check_cases(cfg, angle_flag, angles, seed_flag, seeds) -> None:
    """Every angle and seed of a multi-case command must make a valid config."""
    for flag, section, key, values in (
        (angle_flag, "chute", "angle_deg", angles),
        (seed_flag, "insertion", "seed", seeds),
    ):
        for value in values or ():
            try:
                replace(cfg, **{section: {key: value}})
            except ConfigError as e:
                raise ConfigError(f"{flag} {value!r}: {e}") from None


def cmd_sweep(args, argv) -> int:
    cfg = load_config(args.config, args.overrides)
    refuse_periodic(cfg, "sweep")
    if args.over is not None:
        return _sweep_over(cfg, args, argv)
    if args.angles is None:
        args.angles = [15.0, 30.0, 45.0, 60.0]
    refuse_angles(cfg, "sweep --angles")
    if cfg.fill.enabled and args.distributed:
        raise ConfigError(
            "fill.enabled = true with --distributed: the processes would each write fill.state; allowed: "
            "a sweep of one process, or fill.enabled = false"
        )
    for flag in ("--angles", "--seeds"):
        kept, note = distinct(flag, getattr(args, flag[2:]))
        setattr(args, flag[2:], kept)
        if note:
            print(f"{PROG} sweep: {note}", file=sys.stderr)
    _check_cases(cfg, "--angles", args.angles, "--seeds", args.seeds)
    _check_out_file(args.out, args.overwrite)
    if not args.distributed:  # (a distributed sweep writes no checkpoint)
        _check_checkpoint_path(args.out + CHECKPOINT_SUFFIX, args.overwrite)
    if args.figures is not None:
        _check_out_dir("--figures", args.figures)
    _check_case(cfg)
    from jaxchute import distributed  # no jax until initialize; jax.distributed before any other use of jax

    if args.distributed:
        try:
            distributed.check_environment()
        except ValueError as e:
            raise UsageError(str(e)) from None
    _start_jax()

    process, n_processes = distributed.initialize() if args.distributed else (0, 1)
    # the results file is process 0's (checked by every process above, claimed by process 0)
    output = args.claims.enter_context(_claimed(lambda: Output(args.out, args.overwrite))) if process == 0 else None
    from jaxchute.results import write_results
    from jaxchute.sweep import run_cases

    seeds = args.seeds if args.seeds is not None else [cfg.insertion.seed]
    cases = [(a, s) for a in args.angles for s in seeds]
    mine = [cases[i] for i in distributed.share(len(cases), process, n_processes)]
    where = f" (process {process} of {n_processes}: {len(mine)} of them)" if n_processes > 1 else ""
    batches = (
        f"a batch of {args.batch_size} slots"
        if args.batch_size
        else "a batch of slots holding 2000 particles per CPU device, or as many as memory holds elsewhere"
    )
    print(
        f"{PROG} sweep: {len(args.angles)} angles x {len(seeds)} seeds = {len(cases)} cases{where}, in {batches}",
        file=sys.stderr,
        flush=True,
    )
    t0 = time.perf_counter()
    checkpoint = None
    if n_processes == 1:  # checkpoints of one process's sweep (a distributed one restarts whole)
        from jaxchute.sweep import n_slots_for

        meta = {
            "command": "sweep",
            "cases": mine,
            "out": args.out,
            "figures": None if args.figures is None else os.path.abspath(args.figures),
            "n_slots": n_slots_for(cfg, len(mine), args.batch_size),
            "command_line": _command_line(argv),
        }
        checkpoint = _checkpointer(cfg, args.out, meta)
    fill = {}
    if cfg.fill.enabled:  # each case's settled fill, the missing ones settled in one batch first
        from jaxchute.driver import SimulationFault
        from jaxchute.sweep import n_slots_for

        try:
            slots = n_slots_for(cfg, len(mine), args.batch_size)
            fill["settled"] = _settled_fills(cfg, args, mine, _command_line(argv), slots)
        except SimulationFault as e:
            print(f"{PROG}: numerical fault: {e} (nothing written)", file=sys.stderr)
            return EXIT_FAULT
    with _ResumeHint(checkpoint):
        results = run_cases(
            cfg,
            mine,
            progress=True,
            batch_size=args.batch_size,
            checkpoint=checkpoint,
            remember=True,
            compile_ahead=True,
            **fill,
        )
    print(f"{PROG} sweep: done in {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    if n_processes > 1:
        part = write_results(
            distributed.part_path(args.out, process, n_processes), results, command=_command_line(argv)
        )
        if process != 0:
            print(f"process {process}: wrote {part}; process 0 merges the parts into {args.out}")
            return 0
        results = distributed.merge(args.out, len(cases), n_processes, command=_command_line(argv), output=output)
        return _report_sweep(results, args.out, args.figures)
    return _finish_sweep(results, output, args.figures, _command_line(argv), checkpoint)


def _sweep_over(cfg, args, argv) -> int:
    """`sweep --over KEY=V1,V2,...`: every value with every seed, ONE vmapped program
    (sweep.run_variants), at the config's angle."""
    from jaxchute import parameters

    key, values = args.over
    for flag, given in (
        ("--angles", args.angles is not None),
        ("--distributed", args.distributed),
        ("--figures", args.figures is not None),
    ):
        if given:
            raise UsageError(
                f"{flag} with --over {key}=...: allowed: --over alone (its cases run at chute.angle_deg; draw its "
                "figures from the results file)"
            )
    refuse_fill(cfg, "sweep --over")
    parameters.check_keys([key], flag="--over")
    values, note = distinct("--over", values)
    if note:
        print(f"{PROG} sweep: {note}", file=sys.stderr)
    seeds, note = distinct("--seeds", args.seeds if args.seeds is not None else [cfg.insertion.seed])
    if note:
        print(f"{PROG} sweep: {note}", file=sys.stderr)
    _check_cases(cfg, "--angles", [], "--seeds", seeds)
    variants = _variants(cfg, key, values, seeds)
    _check_out_file(args.out, args.overwrite)
    _check_checkpoint_path(args.out + CHECKPOINT_SUFFIX, args.overwrite)
    _check_case(cfg)
    _start_jax()
    output = args.claims.enter_context(_claimed(lambda: Output(args.out, args.overwrite)))
    from jaxchute.sweep import n_slots_for, run_variants

    print(
        f"{PROG} sweep: {len(values)} values of {key} x {len(seeds)} seeds = {len(variants)} cases, one vmapped batch",
        file=sys.stderr,
        flush=True,
    )
    meta = {
        "command": "sweep",
        "over": [key, values],
        "seeds": seeds,
        "cases": [[v, s] for v in values for s in seeds],  # (value of the key, seed)
        "out": args.out,
        "figures": None,
        "n_slots": n_slots_for(parameters.fastest(cfg, [c for c, _ in variants]), len(variants), args.batch_size),
        "command_line": _command_line(argv),
    }
    checkpoint = _checkpointer(cfg, args.out, meta)
    t0 = time.perf_counter()
    with _ResumeHint(checkpoint):
        results = run_variants(
            cfg, variants, progress=True, batch_size=meta["n_slots"], label=f"sweep over {key}", checkpoint=checkpoint
        )
    print(f"{PROG} sweep: done in {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    return _finish_over(results, variants, key, output, meta["command_line"], checkpoint)


def _variants(cfg, key, values, seeds) -> list:
    """The (config, seed) cases of `sweep --over KEY=values`: each value with each seed."""
    from jaxchute import parameters

    variants = []
    for v in values:
        try:
            case = parameters.config_at(cfg, {key: v})
        except ConfigError as e:
            raise ConfigError(f"--over {key}={v:g}: {e}") from None
        variants += [(case, s) for s in seeds]
    return variants


def _finish_over(results, variants, key, output, command, checkpoint) -> int:
    from jaxchute import parameters
    from jaxchute.results import write_results

    for r, (case, _) in zip(results, variants):
        r.extra_attrs.update({"sweep_key": key, "sweep_value": parameters.values_of(case, [key])[0]})
    write_results(output.path, results, command=command, output=output)
    if checkpoint is not None:
        checkpoint.done()
    print(_over_table(results, key))
    print(f"wrote {output.path}")
    return _fault_status(results)


def _over_table(results, key) -> str:
    """The table of `sweep --over`: per case the key's value, the seed, exits and losses, the
    per-case observables, and a drum's bed (radial segregation, repose angle) where it has one."""
    shown = _table_observables()
    bed = [k for k in ("radial_segregation", "repose_angle_deg") if any(k in r.extra_attrs for r in results)]
    header = (key, "seed", "n_exited", "n_lost", *(o.symbol for o in shown), *bed)
    rows = [
        [
            _fmt(r.extra_attrs["sweep_value"]),
            str(r.seed),
            str(r.n_exited),
            str(r.n_lost),
            *(_fmt(getattr(r, o.name, math.nan)) for o in shown),
            *(_fmt(r.extra_attrs.get(k, math.nan)) for k in bed),
        ]
        for r in results
    ]
    return _aligned(header, rows)


def _finish_sweep(results, output, figures, command, checkpoint) -> int:
    from jaxchute.results import write_results

    write_results(output.path, results, command=command, output=output)
    if checkpoint is not None:
        checkpoint.done()
    return _report_sweep(results, output.path, figures)


def _report_sweep(results, out, figures) -> int:
    print(_sweep_table(results))
    print()
    print(_angle_table(results))
    for r in results:
        if not r.completed and "t_end" not in r.message:
            print(f"angle {_fmt(r.angle_deg)} seed {r.seed}: {r.message}")
    if results:
        print("neighbour-list rebuilds per case: " + ", ".join(str(r.extra_attrs.get("n_rebuilds")) for r in results))
    print(f"wrote {out}")
    if figures is not None:
        from jaxchute.plots import PlotInputError, plot_files

        try:
            written = plot_files([out], Path(figures))
        except (OSError, PlotInputError):  # the folder became a file (or unwritable) during the sweep
            raise UsageError(
                f"--figures {figures}: no folder to write in any more, the results are in {out}; allowed: "
                f"a folder (draw them with: jaxchute plot {out} --out DIR)"
            ) from None
        print(f"wrote {len(written)} figures to {figures}")
    return _fault_status(results)


def _angle_table(results) -> str:
    """Per angle: S, S_w and the noise floor as mean +- spread (std over seeds)."""
    from jaxchute.observables import BY_ANGLE, by_angle

    def cell(row, name):
        spread = row[name + "_spread"]
        return _fmt(row[name]) + ("" if spread != spread else f" +- {_fmt(spread)}")

    header = ("angle_deg", "seeds", *BY_ANGLE)
    rows = [
        [_fmt(r["angle_deg"]), str(r["n_seeds"]), *(cell(r, symbol) for symbol in BY_ANGLE)] for r in by_angle(results)
    ]
    return "mean +- spread (std) over seeds:\n" + _aligned(header, rows)


def _table_observables():
    """The observables of the per-case table and of `run`'s summary (declaration order)."""
    from jaxchute.observables import OBSERVABLES

    return [o for o in OBSERVABLES if o.in_table]


def _sweep_table(results) -> str:
    """The S table of a sweep: one row per case (angle_deg, seed, n_exited, n_lost, then the
    observables declared in_table: S, S_w, noise_floor), columns aligned."""
    shown = _table_observables()
    header = ("angle_deg", "seed", "n_exited", "n_lost", *(o.symbol for o in shown))
    rows = [
        [
            _fmt(r.angle_deg),
            str(r.seed),
            str(r.n_exited),
            str(r.n_lost),
            *(_fmt(getattr(r, o.name, math.nan)) for o in shown),
        ]
        for r in results
    ]
    return _aligned(header, rows)


def _aligned(header, rows) -> str:
    """A header and rows of strings as right-aligned columns."""
    widths = [max(len(c), *(len(row[i]) for row in rows)) if rows else len(c) for i, c in enumerate(header)]
    return "\n".join("  ".join(x.rjust(w) for x, w in zip(row, widths)) for row in [list(header), *rows])


def cmd_optimise(args, argv) -> int:
    cfg = load_config(args.config, args.overrides)
    refuse_periodic(cfg, "optimise")
    refuse_fill(cfg, "optimise")
    args.seeds, note = distinct("--seeds", args.seeds)
    if note:
        print(f"{PROG} optimise: {note}", file=sys.stderr)
    if args.params is None or "chute.angle_deg" in args.params:
        refuse_angles(cfg, "optimise")
    if args.params is not None:
        return _optimise_design(cfg, args, argv)
    for flag, keyed in (("--bounds", args.bounds_by_key), ("--init", args.init_by_key)):
        if keyed:
            raise UsageError(
                f"{flag} {keyed[0][0]}=...: a key's {flag[2:]} needs --params; allowed: --params KEY[,KEY...] "
                f"with {flag} KEY=..., or the angle-only {flag} {'LO,HI' if flag == '--bounds' else 'DEG'}"
            )
    if args.bounds is None:
        args.bounds = (15.0, 60.0)
    _check_cases(cfg, "--bounds", args.bounds, "--seeds", args.seeds)
    init = args.init
    if init is None:  # chute.angle_deg, or the middle of the bounds where it lies outside them
        inside = args.bounds[0] <= cfg.chute.angle_deg <= args.bounds[1]
        init = cfg.chute.angle_deg if inside else 0.5 * (args.bounds[0] + args.bounds[1])
    _check_cases(cfg, "--init", [init], "--seeds", None)
    if not args.bounds[0] <= init <= args.bounds[1]:
        raise UsageError(
            f"--init {init!r} lies outside --bounds {args.bounds[0]!r},{args.bounds[1]!r}; "
            f"allowed: an angle between them"
        )
    output = _claim_out(args, args.out, args.overwrite)
    _check_checkpoint_path(args.out + CHECKPOINT_SUFFIX, args.overwrite)
    _check_case(cfg, optimise=True)
    _start_jax()
    from jaxchute.optimise import optimise

    seeds = args.seeds if args.seeds is not None else [cfg.insertion.seed]
    o = cfg.optimise
    how = (
        f"smoothed estimator: {o.n_perturbations} antithetic pairs per seed, sigma {_fmt(o.perturbation_deg)} deg"
        if o.estimator == "smoothed"
        else f"pathwise estimator, tangents damped at {_fmt(o.tangent_damping)}/s"
    )
    cap = f", mean exit speed capped at {_fmt(o.max_exit_speed)} m/s" if o.max_exit_speed > 0 else ""
    print(
        f"{PROG} optimise: {o.objective} from {_fmt(init)} deg in [{_fmt(args.bounds[0])}, {_fmt(args.bounds[1])}], "
        f"{args.steps} Adam steps of {_fmt(o.learning_rate)} deg, seeds {','.join(map(str, seeds))}; {how}{cap}",
        file=sys.stderr,
        flush=True,
    )
    meta = {
        "command": "optimise",
        "cases": [],
        "out": args.out,
        "init": init,
        "bounds": list(args.bounds),
        "steps": args.steps,
        "seeds": seeds,
        "command_line": _command_line(argv),
    }
    checkpoint = _checkpointer(cfg, args.out, meta)
    with _ResumeHint(checkpoint):
        (history,) = optimise(cfg, [init], args.bounds, args.steps, seeds, progress=True, checkpoint=checkpoint)
    return _finish_optimise(history, output, meta["command_line"], checkpoint)


def _by_key(flag: str, pairs) -> dict:
    """{key: value} of repeated `flag` KEY=... options, each key once."""
    out = {}
    for key, value in pairs or ():
        if key in out:
            raise UsageError(f"{flag} {key} given twice; allowed: one {flag} per key")
        out[key] = value
    return out


def _optimise_design(cfg, args, argv) -> int:
    """`optimise --params`: projected Adam on several config keys (optimise.optimise_design)."""
    from jaxchute import parameters  # numpy only

    for flag, plain, form in (("--bounds", args.bounds, "KEY=LO,HI"), ("--init", args.init, "KEY=VALUE")):
        if plain is not None:
            raise UsageError(f"{flag} {plain!r} names no key; allowed with --params: {flag} {form}, once per key")
    bounds, starts = parameters.check_design(
        cfg, args.params, _by_key("--bounds", args.bounds_by_key), _by_key("--init", args.init_by_key)
    )
    seeds = args.seeds if args.seeds is not None else [cfg.insertion.seed]
    _check_cases(cfg, "--bounds", [], "--seeds", seeds)
    parameters.check_estimator(cfg)
    o = cfg.optimise
    output = _claim_out(args, args.out, args.overwrite)
    _check_checkpoint_path(args.out + CHECKPOINT_SUFFIX, args.overwrite)
    _check_case(cfg, optimise=True)
    _start_jax()
    from jaxchute.optimise import optimise_design

    here = ", ".join(f"{k} {_fmt(starts[k])} in [{_fmt(bounds[k][0])}, {_fmt(bounds[k][1])}]" for k in args.params)
    limits = (f", mean exit speed capped at {_fmt(o.max_exit_speed)} m/s" if o.max_exit_speed > 0 else "") + (
        f", throughput at least {_fmt(o.min_throughput)} kg/s" if o.min_throughput > 0 else ""
    )
    print(
        f"{PROG} optimise: {o.objective} from {here}; {args.steps} Adam steps of {_fmt(o.learning_rate_fraction)} "
        f"of each width, seeds {','.join(map(str, seeds))}; smoothed estimator: {o.n_perturbations} antithetic "
        f"pairs per seed, sigma {_fmt(o.perturbation_fraction)} of each width{limits}",
        file=sys.stderr,
        flush=True,
    )
    meta = _keys_meta("optimise", args, argv, bounds, seeds, init=starts)
    checkpoint = _checkpointer(cfg, args.out, meta)
    with _ResumeHint(checkpoint):
        design = optimise_design(
            cfg, args.params, bounds, starts, args.steps, seeds, progress=True, checkpoint=checkpoint
        )
    return _finish_design(design, output, meta["command_line"], checkpoint)


def _keys_meta(command, args, argv, bounds, seeds, **more) -> dict:
    """The checkpoint's meta of a fit of config keys (optimise --params, calibrate): the
    command, its keys, their bounds, steps, seeds and command line, and `more`."""
    meta = {
        "command": command,
        "cases": [],
        "out": args.out,
        "params": list(args.params),
        "bounds": {k: list(b) for k, b in bounds.items()},
        **more,
        "steps": args.steps,
        "seeds": seeds,
        "command_line": _command_line(argv),
    }
    return meta


def _finish_design(design, output, command, checkpoint) -> int:
    """Write an optimisation of several keys (runs and /optimisation), print its path."""
    from jaxchute.results import write_results

    write_results(
        output.path, design.runs, command=command, extra_groups={"optimisation": design.group()}, output=output
    )
    if checkpoint is not None:
        checkpoint.done()
    header = ("iteration", *design.keys, "J", "objective", "mean_exit_speed", "throughput")
    rows = [
        [str(k + 1), *(_fmt(x) for x in point), _fmt(j), _fmt(f), _fmt(v), _fmt(q)]
        for k, (point, j, f, v, q) in enumerate(
            zip(
                design.path,
                design.objective,
                design.scalars["value_objective"],
                design.scalars["value_mean_exit_speed"],
                design.scalars["value_throughput"],
            )
        )
    ]
    print(_aligned(header, rows))
    best = ", ".join(f"{k} {_fmt(x)}" for k, x in zip(design.keys, design.best))
    final = ", ".join(f"{k} {_fmt(x)}" for k, x in zip(design.keys, design.final))
    print(f"best {best} (least J evaluated); final iterate {final}; {design.n_simulations} simulations")
    print(f"wrote {output.path}")
    return _fault_status(design.runs)


def _finish_optimise(history, output, command, checkpoint) -> int:
    """Write an optimisation's results (runs and /optimisation), print its path; the checkpoint goes."""
    from jaxchute.results import write_results

    write_results(
        output.path, history.runs, command=command, extra_groups={"optimisation": history.group()}, output=output
    )
    if checkpoint is not None:
        checkpoint.done()
    header = ("iteration", "angle_deg", "J", "dJ/dangle", "objective", "mean_exit_speed")
    rows = [
        [str(k + 1), _fmt(a), _fmt(j), _fmt(g), _fmt(f), _fmt(v)]
        for k, (a, j, g, f, v) in enumerate(
            zip(
                history.angle_deg,
                history.objective,
                history.gradient,
                history.scalars["value_objective"],
                history.scalars["value_mean_exit_speed"],
            )
        )
    ]
    print(_aligned(header, rows))
    print(
        f"best angle {_fmt(history.best_angle_deg)} deg (least J evaluated), final iterate "
        f"{_fmt(history.final_angle_deg)} deg, {history.n_simulations} simulations"
    )
    print(f"wrote {output.path}")
    return _fault_status(history.runs)


def cmd_calibrate(args, argv) -> int:
    from jaxchute import calibrate as cal  # numpy only until a run

    overrides = list(args.overrides)
    if args.inflow is not None:
        if not os.path.isfile(args.inflow):
            raise UsageError(f"--inflow {args.inflow}: no such file; allowed: an insert_*.csv of release times")
        overrides.append(f"insertion.replay={json.dumps(os.path.abspath(args.inflow))}")
    cfg = load_config(args.config, overrides)
    refuse_periodic(cfg, "calibrate")
    refuse_fill(cfg, "calibrate")
    args.seeds, note = distinct("--seeds", args.seeds)
    if note:
        print(f"{PROG} calibrate: {note}", file=sys.stderr)
    seeds = args.seeds if args.seeds is not None else ([cfg.insertion.seed] if args.inflow else [0, 1])
    if args.inflow is not None and len(seeds) > 1:
        raise UsageError(
            f"--seeds {','.join(map(str, seeds))} with --inflow: a replayed inflow is the same for every seed; "
            "allowed: one seed"
        )
    _check_cases(cfg, "--angle", [args.angle], "--seeds", seeds)
    cfg = replace(cfg, chute={"angle_deg": args.angle})
    bounds = {}
    for key, b in args.bounds:
        if key in bounds:
            raise UsageError(f"--bounds {key} given twice; allowed: one --bounds per key")
        bounds[key] = b
    bounds = cal.check_parameters(cfg, args.params, bounds)
    for path, flag in ((args.exits, "--exits"), (args.series, "--series")):
        if path is not None and not os.path.isfile(path):
            raise UsageError(f"{flag} {path}: no such file; allowed: a CSV file")
    observed = cal.read_observed(cfg, args.exits, args.series)
    output = _claim_out(args, args.out, args.overwrite)
    _check_checkpoint_path(args.out + CHECKPOINT_SUFFIX, args.overwrite)
    _check_case(cfg)
    _start_jax()

    print(
        f"{PROG} calibrate: {','.join(args.params)} at {_fmt(args.angle)} deg against {observed.exit_time.size} "
        f"observed exits, {args.steps} Adam steps, {args.pairs} pairs per seed, seeds {','.join(map(str, seeds))}",
        file=sys.stderr,
        flush=True,
    )
    meta = _keys_meta("calibrate", args, argv, bounds, seeds, pairs=args.pairs)
    checkpoint = _checkpointer(cfg, args.out, meta)
    with _ResumeHint(checkpoint):
        fit = cal.calibrate(
            cfg,
            observed,
            args.params,
            bounds,
            args.steps,
            seeds,
            n_pairs=args.pairs,
            progress=True,
            checkpoint=checkpoint,
        )
    return _finish_calibrate(fit, seeds, output, meta["command_line"], checkpoint)


def _finish_calibrate(fit, seeds, output, command, checkpoint) -> int:
    """Write a calibration's results (each seed's run at the fitted values and /calibration),
    print its tables, draw its figure beside it; the checkpoint goes."""
    from jaxchute.plots import plot_files
    from jaxchute.results import write_results

    out, bounds = str(output.path), fit.bounds
    final = fit.last.results[:: fit.last.n_simulations // len(seeds)]  # each seed's run at the fitted values
    write_results(out, final, command=command, extra_groups={"calibration": fit.group()}, output=output)
    if checkpoint is not None:
        checkpoint.done()
    header = ("iteration", "simulations", *fit.keys, "objective")
    rows = [
        [str(k + 1), str(n), *(_fmt(x) for x in row), _fmt(j)]
        for k, (n, row, j) in enumerate(zip(fit.simulations, fit.path, fit.objective))
    ]
    print(_aligned(header, rows))
    print()
    print(
        _aligned(
            ("parameter", "start", "fitted", "SE", "bounds"),
            [
                [k, _fmt(x0), _fmt(v), _fmt(e), f"[{_fmt(bounds[k][0])}, {_fmt(bounds[k][1])}]"]
                for k, x0, v, e in zip(fit.keys, fit.path[0], fit.values, fit.errors)
            ],
        )
    )
    print(f"{fit.n_simulations} simulations")
    for png in plot_files([out], os.path.dirname(os.path.abspath(out)), note=lambda m: None):
        print(f"wrote {png}")
    print(f"wrote {out}")
    return _fault_status(final)


def cmd_plot(args, argv) -> int:
    for f in args.files:
        if not os.path.isfile(f):
            raise UsageError(f"{f}: no such results file")
    first = Path(args.files[0])
    out = (
        Path(args.out)
        if args.out is not None
        else first.with_name((first.name[:-3] if first.name.endswith(".h5") else first.name) + "_plots")
    )
    _check_out_dir("--out", str(out))
    from jaxchute.plots import PlotInputError, plot_files  # numpy, h5py, matplotlib: only now

    try:
        written = plot_files(args.files, out, snapshot_time=args.snapshot_time)
    except PlotInputError as e:
        raise UsageError(str(e)) from None
    for path in written:
        print(path)
    return 0


def cmd_export_liggghts(args, argv) -> int:
    cfg = load_config(args.config, _case_overrides(args))
    from jaxchute.liggghts import CASE, MESHES, check_segments, write_deck  # numpy only

    if args.pipe_segments is not None:
        check_segments(args.pipe_segments, "--pipe-segments")
    _check_out_dir("--out", args.out)
    if cfg.insertion.replay:
        from jaxchute.insertion import read_replay

        read_replay(cfg)

    deck = write_deck(cfg, cfg.chute.angle_deg, cfg.insertion.seed, args.out, segments=args.pipe_segments)
    box = ()
    if cfg.collection.enabled:
        from jaxchute.collection import walls

        box = tuple(f"{w.name}.stl" for w in walls(cfg))
    for name in (deck.name, CASE, *MESHES, *box):
        print(f"wrote {deck.parent / name}")
    print(f"run it with: cd {shlex.quote(str(deck.parent))} && liggghts -in {deck.name}")
    return 0


def cmd_export_lammps(args, argv) -> int:
    cfg = load_config(args.config, _case_overrides(args))
    _check_out_dir("--out", args.out)
    if args.dump_every < 0:
        raise ConfigError(f"--dump-every {args.dump_every}: allowed: 0 (no dump) or a number of steps > 0")
    from jaxchute import lammps, periodic_bed

    lammps.check_exportable(cfg)
    if args.start:
        from jaxchute.results import load_group

        bed = periodic_bed.continued(_start_bed(args.start, load_group))
    else:
        bed = periodic_bed.inflow(cfg, cfg.insertion.seed)
    if len(bed) != periodic_bed.n_base(cfg) + cfg.periodic.n_particles:
        raise ConfigError(
            f"--start {args.start}: its bed has {len(bed)} spheres, the config's {periodic_bed.n_base(cfg)} + "
            f"{cfg.periodic.n_particles}; allowed: the results of this config"
        )
    n_steps = math.ceil(cfg.run.t_end / cfg.run.dt - 1e-9)
    deck = lammps.write_deck(cfg, bed, args.out, n_steps, args.dump_every)
    for name in (deck.name, "data.periodic"):
        print(f"wrote {deck.parent / name}")
    print(f"run it with: cd {shlex.quote(str(deck.parent))} && lmp -in {deck.name}")
    return 0


def _start_bed(path, load_group) -> dict:
    """/periodic/final of a results file, or a clear error."""
    if not os.path.isfile(path):
        raise ConfigError(f"--start {path}: no such file; allowed: the results file of a periodic run")
    try:
        return load_group(path, "periodic")["final"]
    except (KeyError, OSError) as e:
        raise ConfigError(f"--start {path}: not the results of a periodic run ({e}); allowed: such a file") from None


# --------------------------------------------------------------------------------------------
# validate: the physics checks of physics.md as one table (the report is validation.py's).
# --------------------------------------------------------------------------------------------


def cmd_validate(args, argv) -> int:
    if args.reference is not None and not os.path.isdir(args.reference):
        raise UsageError(
            f"--reference {args.reference}: no such directory; allowed: a directory with "
            f"LIGGGHTS's collision.csv and incline.csv (tests/data/liggghts)"
        )
    out = Path(args.out) if args.out is not None else None
    if out is not None:
        _check_out_dir("--out", args.out)
    _start_jax()
    from jaxchute import validation  # imports jax: only now

    reference = Path(args.reference) if args.reference is not None else validation.reference_dir()
    found = {name: validation.read_reference(reference, name) for name in validation.REFERENCE_FILES}
    if any(v is None for v in found.values()):
        where = "no reference directory found" if reference is None else f"in {reference}"
        status = ", ".join(f"{name} {'found' if v is not None else 'missing'}" for name, v in found.items())
        print(
            f"{PROG} validate: LIGGGHTS reference incomplete ({where}; {status}): those columns stay empty",
            file=sys.stderr,
        )
    cases = validation.report_cases(args.quick, found)
    rows = []
    for i, (label, run) in enumerate(cases, 1):
        t0 = time.perf_counter()
        print(f"{PROG} validate: [{i}/{len(cases)}] {label} ...", file=sys.stderr, flush=True)
        new = run()
        rows += new
        results = ", ".join(f"{r['quantity']} {r['result']}" for r in new)
        print(
            f"{PROG} validate: [{i}/{len(cases)}] {label}: {results} ({time.perf_counter() - t0:.1f} s)",
            file=sys.stderr,
            flush=True,
        )
    print(validation.markdown(rows))
    print()
    print(validation.summary(rows))
    if out is not None:
        validation.write_report(out, rows, args.quick, reference)
        print(f"wrote {out / 'validation.md'} and {out / 'validation.csv'}")
    return 1 if any(r["result"] == "FAIL" for r in rows) else 0


# --------------------------------------------------------------------------------------------


def _command_line(argv: Sequence[str]) -> str:
    return shlex.join([PROG, *argv])


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split())


def _start_jax(**settings) -> None:
    """jaxchute's process-wide JAX settings (runtime.configure, with `settings`), before the first
    jax import; a bad environment variable (JAXCHUTE_CACHE_DIR, ...) is a UsageError."""
    from jaxchute.runtime import configure

    try:
        configure(**settings)
    except ValueError as e:
        raise UsageError(str(e)) from None


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit status (module docstring: 0, 1, 2, 3 or 130)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse's own errors (status 2, one line) and --help (status 0)
        return e.code if isinstance(e.code, int) else (0 if e.code is None else EXIT_BAD_INPUT)
    previous = interrupts.install()  # SIGTERM: as Ctrl-C (a checkpoint), exit status 143
    try:
        with ExitStack() as claims:  # the output files' claims (outputs.py), held to the end
            args.claims = claims
            return args.func(args, argv)
    except (ConfigError, UsageError, OutputError) as e:
        print(f"{PROG}: error: {_one_line(e)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt as e:
        what = "terminated (SIGTERM)" if isinstance(e, interrupts.Terminated) else "interrupted"
        after = e.args[0] if e.args else "an earlier results file of that name is intact"
        print(f"{PROG}: {what} ({after})", file=sys.stderr)
        return interrupts.exit_status(e)
    finally:
        interrupts.restore(previous)
