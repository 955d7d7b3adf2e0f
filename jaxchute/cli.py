"""The ``jaxchute`` command line (docs/interface.md).

    jaxchute run      [CONFIG] [--angle DEG] [--seed N] [--set K=V]... [--out FILE.h5]
    jaxchute sweep    [CONFIG] --angles 15,30,45,60 [--seeds 0,1,2,3] [--set K=V]... [--out FILE.h5]
    jaxchute optimise [CONFIG] [--init DEG] [--bounds LO,HI] [--steps K] [--seeds ...] [--out FILE.h5]
    jaxchute plot     FILE.h5 [--out DIR]
    jaxchute export-liggghts [CONFIG] [--angle DEG] [--seed N] --out DIR
    jaxchute validate [--out DIR]

A bad config (or a bad argument value) is one line ``jaxchute: error: ...`` on stderr and exit
status 2, before anything heavy is imported: jax is imported only once a command has a valid
config and is about to simulate.
"""

from __future__ import annotations

import argparse
import math
import os
import shlex
import sys
from typing import Sequence

from jaxchute.config import ConfigError, load_config, replace

PROG = "jaxchute"


class UsageError(Exception):
    """A bad command-line value that is not a config key (reported like a ConfigError)."""


# --------------------------------------------------------------------------------------------
# Argument types.
# --------------------------------------------------------------------------------------------

def _list_of(convert, what: str):
    def parse(text: str):
        try:
            values = [convert(x) for x in text.split(",") if x.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of {what}")
        if not values:
            raise argparse.ArgumentTypeError(f"{text!r}: expected at least one of {what}")
        return values
    return parse


_angles = _list_of(float, "angles in degrees, e.g. 15,30,45,60")
_seeds = _list_of(int, "integer seeds, e.g. 0,1,2,3")


def _bounds(text: str) -> tuple[float, float]:
    values = _list_of(float, "two angles LO,HI")(text)
    if len(values) != 2 or not values[0] < values[1]:
        raise argparse.ArgumentTypeError(f"{text!r}: expected LO,HI with LO < HI, e.g. 15,60")
    return values[0], values[1]


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer")
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected an integer >= 1")
    return value


# --------------------------------------------------------------------------------------------
# The parser.
# --------------------------------------------------------------------------------------------

def _add_config(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", nargs="?", metavar="CONFIG",
                   help="a TOML case (default: the packaged paper case, configs/paper.toml)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="K=V",
                   help='override a config key, value in TOML syntax (repeatable), e.g. '
                        '--set insertion.n_particles=500 --set run.precision="float64"')


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG, description="Differentiable DEM of granular flow down a half-pipe chute.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("run", help="simulate one case", description="Simulate one case.")
    _add_config(p)
    p.add_argument("--angle", type=float, metavar="DEG", help="chute angle (default chute.angle_deg)")
    p.add_argument("--seed", type=int, metavar="N", help="insertion seed (default insertion.seed)")
    p.add_argument("--out", default="jaxchute_run.h5", metavar="FILE.h5",
                   help="results file (default %(default)s)")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("sweep", help="simulate a grid of angles and seeds",
                       description="Simulate every angle with every seed; print the S table.")
    _add_config(p)
    p.add_argument("--angles", type=_angles, default=[15.0, 30.0, 45.0, 60.0], metavar="A,B,...",
                   help="angles in degrees (default 15,30,45,60)")
    p.add_argument("--seeds", type=_seeds, default=None, metavar="S,T,...",
                   help="insertion seeds (default insertion.seed)")
    p.add_argument("--out", default="jaxchute_sweep.h5", metavar="FILE.h5",
                   help="results file (default %(default)s)")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("optimise", aliases=["optimize"], help="find the angle that minimises S_w",
                       description="Gradient-based search of the chute angle minimising S_w.")
    _add_config(p)
    p.add_argument("--init", type=float, default=None, metavar="DEG",
                   help="starting angle (default chute.angle_deg)")
    p.add_argument("--bounds", type=_bounds, default=(15.0, 60.0), metavar="LO,HI",
                   help="angle bounds in degrees (default 15,60)")
    p.add_argument("--steps", type=_positive_int, default=10, metavar="K",
                   help="optimiser iterations (default %(default)s)")
    p.add_argument("--seeds", type=_seeds, default=None, metavar="S,T,...",
                   help="seeds averaged in the objective (default insertion.seed)")
    p.add_argument("--out", default="jaxchute_optimise.h5", metavar="FILE.h5",
                   help="results file (default %(default)s)")
    p.set_defaults(func=cmd_optimise)

    p = sub.add_parser("plot", help="the paper's figures from a results file",
                       description="Draw the paper's figures from a results file.")
    p.add_argument("file", metavar="FILE.h5", help="a results file written by jaxchute")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="figure directory (default: FILE's name without .h5, plus _plots)")
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser("export-liggghts", help="write a case as a LIGGGHTS deck",
                       description="Write one case as a LIGGGHTS 3.8 input deck.")
    _add_config(p)
    p.add_argument("--angle", type=float, metavar="DEG", help="chute angle (default chute.angle_deg)")
    p.add_argument("--seed", type=int, metavar="N", help="insertion seed (default insertion.seed)")
    p.add_argument("--out", required=True, metavar="DIR", help="deck directory")
    p.set_defaults(func=cmd_export_liggghts)

    p = sub.add_parser("validate", help="the physics checks of physics.md, as a table",
                       description="Run the physics checks of docs/physics.md and print a table.")
    p.add_argument("--out", default=None, metavar="DIR", help="also write the table and data here")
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


def _check_out_file(path: str) -> None:
    if os.path.isdir(path):
        raise UsageError(f"--out {path} is a directory; allowed: a file name such as run.h5")
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        raise UsageError(f"--out {path}: the directory {parent} does not exist")


def _fmt(x) -> str:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return str(x)
    return "nan" if math.isnan(v) else f"{v:.4g}"


def _summary(results, cfg, out: str) -> str:
    n_in, n_ex, n_lost = int(results.n_inserted), int(results.n_exited), int(results.n_lost)
    lines = [
        f"angle {_fmt(cfg.chute.angle_deg)} deg, seed {cfg.insertion.seed}",
        f"particles: inserted {n_in}, exited {n_ex}, lost {n_lost}, "
        f"still in the chute {n_in - n_ex - n_lost}",
        f"S = {_fmt(results.segregation_intensity)}, "
        f"S_w = {_fmt(results.segregation_intensity_weighted)}, "
        f"noise floor = {_fmt(results.segregation_noise_floor)}"
        + (f" (S_w: {_fmt(results.segregation_noise_floor_weighted)})"
           if hasattr(results, "segregation_noise_floor_weighted") else ""),
    ]
    message = getattr(results, "message", "")
    if message:
        lines.append(str(message))
    lines.append(f"wrote {out}")
    return "\n".join(lines)


def cmd_run(args, argv: Sequence[str]) -> int:
    cfg = load_config(args.config, _case_overrides(args))
    _check_out_file(args.out)
    from jaxchute.results import write_results  # these import jax: only now
    from jaxchute.simulate import simulate

    results = simulate(cfg, angle_deg=cfg.chute.angle_deg, seed=cfg.insertion.seed, progress=True)
    write_results(args.out, [results], command=_command_line(argv))
    print(_summary(results, cfg, args.out))
    return 0


def _check_cases(cfg, angle_flag, angles, seed_flag, seeds) -> None:
    """Every angle and seed of a multi-case command must make a valid config."""
    for flag, section, key, values in ((angle_flag, "chute", "angle_deg", angles),
                                       (seed_flag, "insertion", "seed", seeds)):
        for value in values or ():
            try:
                replace(cfg, **{section: {key: value}})
            except ConfigError as e:
                raise ConfigError(f"{flag} {value!r}: {e}") from None


def _not_available(name: str) -> int:
    print(f"{PROG} {name}: not available yet in this version", file=sys.stderr)
    return 2


def cmd_sweep(args, argv) -> int:
    cfg = load_config(args.config, args.overrides)
    _check_cases(cfg, "--angles", args.angles, "--seeds", args.seeds)
    _check_out_file(args.out)
    return _not_available("sweep")


def cmd_optimise(args, argv) -> int:
    cfg = load_config(args.config, args.overrides)
    _check_cases(cfg, "--bounds", args.bounds, "--seeds", args.seeds)
    if args.init is not None:
        _check_cases(cfg, "--init", [args.init], "--seeds", None)
        if not args.bounds[0] <= args.init <= args.bounds[1]:
            raise UsageError(f"--init {args.init!r} lies outside --bounds "
                             f"{args.bounds[0]!r},{args.bounds[1]!r}")
    _check_out_file(args.out)
    return _not_available("optimise")


def cmd_plot(args, argv) -> int:
    if not os.path.isfile(args.file):
        raise UsageError(f"{args.file}: no such results file")
    return _not_available("plot")


def cmd_export_liggghts(args, argv) -> int:
    load_config(args.config, _case_overrides(args))
    return _not_available("export-liggghts")


def cmd_validate(args, argv) -> int:
    return _not_available("validate")


# --------------------------------------------------------------------------------------------

def _command_line(argv: Sequence[str]) -> str:
    return shlex.join([PROG, *argv])


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split())


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit status (0 ok, 2 bad arguments or config)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse's own errors (status 2) and --help (status 0)
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
    try:
        return args.func(args, argv)
    except (ConfigError, UsageError) as e:
        print(f"{PROG}: error: {_one_line(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
