"""A sweep over several machines (jax.distributed): every process runs its share of the cases on
its own devices and writes a part file beside the results file; process 0 merges the parts.

    # on each of P machines (p = 0 .. P-1), with the --out directory on a shared filesystem:
    JAXCHUTE_COORDINATOR=host0:12345 JAXCHUTE_NUM_PROCESSES=P JAXCHUTE_PROCESS_ID=p \\
        jaxchute sweep --distributed --angles ... --seeds ... --out shared/study.h5

On clusters that `jax.distributed.initialize()` recognises by itself (SLURM, Open MPI,
Kubernetes, Cloud TPU) the three variables can be left out. The cases of a sweep are
independent, so the processes never communicate beyond jax.distributed's start: process p runs
cases p, p + P, p + 2P, ... (angle-major order) as one vmapped batch sharded over its local
devices. Part files are written atomically (results.py), so one that exists is complete.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

__all__ = ["initialize", "check_environment", "share", "part_path", "merge"]

ENV = ("JAXCHUTE_COORDINATOR", "JAXCHUTE_NUM_PROCESSES", "JAXCHUTE_PROCESS_ID")


def initialize():
    """Start jax.distributed (from the JAXCHUTE_* variables when set, else the cluster's own
    detection); returns (this process's index, number of processes)."""
    import jax

    given = check_environment()
    if given is not None:
        n_processes, process = given
        jax.distributed.initialize(
            coordinator_address=os.environ[ENV[0]], num_processes=n_processes, process_id=process
        )
    else:
        jax.distributed.initialize()
    return jax.process_index(), jax.process_count()


def check_environment() -> tuple[int, int] | None:
    """(JAXCHUTE_NUM_PROCESSES, JAXCHUTE_PROCESS_ID) where JAXCHUTE_COORDINATOR is set (all three
    then, whole numbers with 0 <= id < processes), None where it is not (the cluster's own
    detection); ValueError naming the variable otherwise. No jax: a command checks it first."""
    if ENV[0] not in os.environ:
        return None
    missing = [k for k in ENV if k not in os.environ]
    if missing:
        raise ValueError(
            f"{ENV[0]} is set but {', '.join(missing)} is not; allowed: all three "
            f"of {', '.join(ENV)}, or none (the cluster's own detection)"
        )
    values = []
    for name in ENV[1:]:
        text = os.environ.get(name, "")
        if not (text.isascii() and text.isdigit()):
            raise ValueError(f"{name} = {text!r}: allowed: a whole number")
        values.append(int(text))
    n_processes, process = values
    if n_processes < 1 or process >= n_processes:
        raise ValueError(
            f"{ENV[1]} = {n_processes}, {ENV[2]} = {process}: allowed: at least 1 process, ids 0 to {ENV[1]} - 1"
        )
    return n_processes, process


def share(n_cases, process, n_processes):
    """Indices of the cases that process `process` of `n_processes` runs."""
    return list(range(process, n_cases, n_processes))


def part_path(out, process, n_processes) -> Path:
    """The part file of one process, a hidden file beside the results file `out`."""
    out = Path(out)
    return out.with_name(f".{out.name}.part{process}of{n_processes}.h5")


def merge(out, n_cases, n_processes, command, timeout_s=24 * 3600, poll_s=2.0, output=None):
    """Wait for every process's part file, write their runs to `out` in case order (`output`: as
    results.write_results), remove the parts; returns the merged Results. Raises TimeoutError
    naming the parts still missing."""
    from jaxchute.results import load_results, write_results

    parts = [part_path(out, p, n_processes) for p in range(n_processes)]
    deadline = time.monotonic() + timeout_s
    while not all(p.exists() for p in parts):
        if time.monotonic() > deadline:
            missing = [str(p) for p in parts if not p.exists()]
            raise TimeoutError(
                f"no part file from {len(missing)} process(es) after {timeout_s:.0f} s: {', '.join(missing)}"
            )
        time.sleep(poll_s)
    runs = [None] * n_cases
    for p, path in enumerate(parts):
        for i, r in zip(share(n_cases, p, n_processes), load_results(path).runs):
            runs[i] = r
    if any(r is None for r in runs):
        raise ValueError(f"the part files of {out} hold fewer runs than the {n_cases} cases")
    write_results(out, runs, command=command, output=output)
    for path in parts:
        path.unlink()
        path.with_suffix(".xdmf").unlink(missing_ok=True)
    return runs
