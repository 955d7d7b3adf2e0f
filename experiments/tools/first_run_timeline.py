"""Where a first run's extra time goes: each chunk's wall time, its program, and what it compiled.

    python -m experiments.tools.first_run_timeline [--angles 30] [--runs 3] [--set K=V ...]

For each angle, runs the packaged case `--runs` times in one process as `jaxchute run` does
(`remember=True, compile_ahead=True`; the compilation cache an empty folder at the first run),
and prints per run: its wall time, the time before its first chunk, and per program (subset
size, contact-list room, neighbour-list room; "compiling" marks the chunk that first called it)
the chunks, their seconds, steps and microseconds per step; the programs compiled in the
background (when submitted and when ready, seconds from the run's start); and the contacts the
run's steps needed per subset size (`Capacities.peaks`), beside the room they had. A first run
pays for its compiles and for the steps it takes with the contact room it first guessed
(model.CONTACTS_PER_PARTICLE); the later runs start from the room the first kept (room.py).
"""

from __future__ import annotations

import argparse
import collections
import os
import tempfile
import time


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--angles", default="30")
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--precision", default="float32")
    p.add_argument("--set", action="append", default=[], metavar="K=V", help="config override")
    a = p.parse_args(argv)
    os.environ["JAXCHUTE_CACHE_DIR"] = tempfile.mkdtemp(prefix="timeline_xla_")  # nothing compiled yet
    import jax

    import jaxchute
    from jaxchute import chunk, room

    jaxchute.configure()
    calls, kept = [], []
    ahead = []
    call, compile_ahead, remember = chunk.Programs.call, chunk.Programs.compile_ahead, room.remember

    def timed_call(self, model, key, program, args):
        first = not self.ran(model, key)
        t = time.perf_counter()
        out = jax.block_until_ready(call(self, model, key, program, args))
        calls.append({"key": key[:3], "first": first, "at": t, "s": time.perf_counter() - t, "steps": int(args[0])})
        return out

    def timed_ahead(self, model, key, args):
        table = self._table(model)
        if key in table.cache or key in table.ahead:
            return
        t, log = time.perf_counter(), ahead  # this run's list: a compile may end after its run
        compile_ahead(self, model, key, args)
        table.ahead[key].add_done_callback(lambda _: log.append((key[:2], t, time.perf_counter())))

    def kept_room(folder, config, angles, capacities):
        kept.append(capacities)
        return remember(folder, config, angles, capacities)

    chunk.Programs.call, chunk.Programs.compile_ahead, room.remember = timed_call, timed_ahead, kept_room
    cfg = jaxchute.load_config(None, [f'run.precision="{a.precision}"', *a.set])
    for angle in (float(x) for x in a.angles.split(",")):
        for run in range(a.runs):
            calls.clear()
            kept.clear()
            ahead = []
            t0 = time.perf_counter()
            jaxchute.simulate(cfg, angle_deg=angle, seed=0, remember=True, compile_ahead=True)
            wall = time.perf_counter() - t0
            print(
                f"{angle:g} deg, run {run + 1}: {wall:.1f} s, {calls[0]['at'] - t0:.1f} s before the first chunk, "
                f"{sum(c['s'] for c in calls):.1f} s in chunks"
            )
            by_program = collections.defaultdict(lambda: [0, 0.0, 0])
            for c in calls:
                row = by_program[(*c["key"], c["first"])]
                row[0], row[1], row[2] = row[0] + 1, row[1] + c["s"], row[2] + c["steps"]
            for (size, (contact_room, wall_room), lists, first), (n, s, steps) in sorted(by_program.items()):
                what = "compiling" if first else "compiled "
                print(
                    f"    size {size:5d}  contact rooms {contact_room:5d} / {wall_room:5d}  lists {lists}  {what}  "
                    f"{n:3d} chunks "
                    f"{s:7.2f} s  {steps:7d} steps  {1e6 * s / max(steps, 1):7.1f} us/step"
                )
            for (size, rooms), submitted, ready in ahead:
                span = f"{submitted - t0:.1f} -> {ready - t0:.1f} s"
                print(f"    in the background: size {size} rooms {rooms[0]} / {rooms[1]} (pairs / walls), {span}")
            capacities = kept[-1]
            need = ", ".join(
                f"{size}: {peak} ({peak / size:.3f} per particle) in room {capacities.contact_room(size)}"
                for size, peak in capacities.peaks
            )
            print(f"    contacts needed per subset size: {need}")


if __name__ == "__main__":
    main()
