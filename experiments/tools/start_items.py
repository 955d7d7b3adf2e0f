"""One `jaxchute` command in this process, with time marks: where a short run's fixed cost goes.

    python -m experiments.tools.start_items MARKS.json run CONFIG [--set K=V ...] --out FILE.h5

Runs jaxchute's command line as `python -m jaxchute` does and writes to MARKS.json, at its last
atexit handler, a list of [what, wall s (time.time), CPU s (process_time)]: this module's start,
jaxchute.cli imported, runtime.configure done (it imports jax), the run's modules imported, and
the start and end of model.build, periodic_bed.inflow, driver.run, driver.initial_state,
driver._call_chunk, driver.judge (a chunk's end: its results read), periodic.summarise and
periodic.write. `items` turns them, with the parent's wall times of the whole process, into the
rows of bench_start's table (`--items`). Only the standard library is imported before jaxchute.
"""

from __future__ import annotations

import atexit
import functools
import json
import sys
import time

MARKS: list = []

WRAPPED = [
    ("jaxchute.periodic_bed", "inflow"),
    ("jaxchute.model", "build"),
    ("jaxchute.driver", "run"),
    ("jaxchute.driver", "initial_state"),
    ("jaxchute.driver", "_call_chunk"),
    ("jaxchute.driver", "judge"),
    ("jaxchute.periodic", "summarise"),
    ("jaxchute.periodic", "write"),
]


def mark(what: str) -> None:
    MARKS.append([what, time.time(), time.process_time()])


def _wrapped(f, name):
    @functools.wraps(f)
    def timed(*args, **kwargs):
        mark(f"{name} start")
        try:
            return f(*args, **kwargs)
        finally:
            mark(f"{name} end")

    return timed


def items(marks: list, started: float, ended: float) -> dict:
    """{item: (wall s, CPU s or None)} of one process from its `marks`, and the parent's wall
    clock when it `started` the process and saw it `ended` (time.time). The chunks' calls are
    summed over the chunks (after a program's first call, a call only dispatches); the steps run
    from the first call's return to the last chunk's results, less the later calls."""
    first, last = {}, {}
    calls = []  # (wall s, CPU s) of each chunk's call
    for what, wall, cpu in marks:
        if what == "_call_chunk end":
            calls.append((wall - last["_call_chunk start"][0], cpu - last["_call_chunk start"][1]))
        first.setdefault(what, (wall, cpu))
        last[what] = (wall, cpu)

    def span(a, b):
        return last[b][0] - first[a][0], last[b][1] - first[a][1]

    called = tuple(sum(c[i] for c in calls) for i in (0, 1))
    steps = span("_call_chunk end", "judge end")
    out = {
        "interpreter start": (first["started"][0] - started, None),
        "import jaxchute.cli": span("started", "jaxchute.cli imported"),
        "config, then runtime.configure (import jax)": span("jaxchute.cli imported", "configured"),
        "import of the run's modules": span("configured", "run modules imported"),
        "model.build": span("build start", "build end"),
        "the bed (periodic_bed.inflow)": span("inflow start", "inflow end"),
        "the start state (initial_state)": span("initial_state start", "initial_state end"),
        "the chunks' calls (the first: tracing, lowering, loading)": called,
        "the steps (from the first call's return to the last chunk's results)": tuple(
            steps[i] - (called[i] - calls[0][i]) for i in (0, 1)
        ),
        "summary and HDF5 file": span("summarise start", "write end"),
        "to main's return and the atexit handlers": span("write end", "exited"),
        "interpreter exit": (ended - last["exited"][0], None),
    }
    run = span("run start", "run end")
    inside = [out[k] for k in list(out)[6:9]]
    out["driver.run's other work"] = (run[0] - sum(w for w, _ in inside), run[1] - sum(c for _, c in inside))
    return out


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    path, command = argv[0], argv[1:]
    mark("started")

    def write():
        mark("exited")
        with open(path, "w") as f:
            json.dump(MARKS, f)

    atexit.register(write)  # first registered: the last to run
    import importlib

    from jaxchute import cli

    mark("jaxchute.cli imported")
    start_jax = cli._start_jax

    def started_jax(**settings):
        start_jax(**settings)
        mark("configured")
        for module, name in WRAPPED:
            m = importlib.import_module(module)
            setattr(m, name, _wrapped(getattr(m, name), name))
        mark("run modules imported")

    cli._start_jax = started_jax
    return cli.main(command)


if __name__ == "__main__":
    sys.exit(main())
