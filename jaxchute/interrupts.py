"""The signals that stop a command: SIGINT (Ctrl-C) and SIGTERM (what a batch scheduler sends)
as exceptions that a run handles alike, and sections that they cannot cut.

    install()                  # SIGTERM raises Terminated (a KeyboardInterrupt) from now on
    with deferred("the results are in r.h5"):
        write()                # a signal now is held, then raised once the block is done

The driver writes its checkpoint on a KeyboardInterrupt, so a SIGTERM writes one too. A write
of a results file or a checkpoint runs `deferred`: a signal arriving in it (where it would be
raised inside h5py's C callbacks and come out as "Exception ignored ...") is raised after the
write completed, so the file is the old one or the new one, never half of one. A SIGTERM that
lands while the garbage collector runs (in one of its callbacks: jax's frees XLA buffers at
every collection; or in a weakref callback or finalizer of what it collects), where a raised
exception is printed as "Exception ignored in ..." and dropped, is sent again RETRY_S later
instead, once the collection is over. Standard library only (the CLI imports it
before jax).
"""

from __future__ import annotations

import contextlib
import gc
import os
import signal
import threading

__all__ = ["Terminated", "install", "restore", "deferred", "exit_status"]

EXIT_SIGINT, EXIT_SIGTERM = 128 + signal.SIGINT, 128 + signal.SIGTERM  # 130, 143: the shells' convention
RETRY_S = 0.01  # s: a SIGTERM that arrived in a garbage collector's callback is sent again after this


class Terminated(KeyboardInterrupt):
    """SIGTERM arrived: handled as Ctrl-C (a checkpoint is written), exit status 143."""


def exit_status(interrupt: BaseException) -> int:
    """130 for Ctrl-C, 143 for SIGTERM."""
    return EXIT_SIGTERM if isinstance(interrupt, Terminated) else EXIT_SIGINT


_collecting = False  # while the garbage collector runs (`_track`, one of gc.callbacks while installed)


def _track(phase, info):
    global _collecting
    _collecting = phase == "start"


def _in_gc_callback(frame) -> bool:
    """Whether `frame` (or a frame that called it) is one of gc.callbacks' functions: there a
    raised exception is printed and dropped."""
    codes = {getattr(callback, "__code__", None) for callback in gc.callbacks}
    while frame is not None:
        if frame.f_code in codes:
            return True
        frame = frame.f_back
    return False


def _terminate(signum, frame):
    if _collecting or _in_gc_callback(frame):  # raised here it would be lost: the signal again once it is done
        threading.Timer(RETRY_S, os.kill, (os.getpid(), signum)).start()
        return
    raise Terminated()


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def install():
    """From now on SIGTERM raises `Terminated` in the main thread (SIGINT keeps Python's
    KeyboardInterrupt); returns the handler it replaced (None outside the main thread, where it
    does nothing: signals go to the main one)."""
    if not _in_main_thread():
        return None
    if _track not in gc.callbacks:
        gc.callbacks.insert(0, _track)  # first: it marks a collection before any other callback runs
    return signal.signal(signal.SIGTERM, _terminate)


def restore(previous) -> None:
    """Put back the SIGTERM handler `install` returned."""
    if previous is not None and _in_main_thread():
        signal.signal(signal.SIGTERM, previous)
        if _track in gc.callbacks and previous is not _terminate:
            gc.callbacks.remove(_track)


_held: list | None = None  # while a deferred section runs: the signals that arrived in it


@contextlib.contextmanager
def deferred(done: str = ""):
    """Run the block with SIGINT and SIGTERM held: one that arrives is raised (KeyboardInterrupt,
    or Terminated for SIGTERM; with `done` as its message, what the block completed) once the
    block has ended without an error. Nested sections hold until the outermost one ends."""
    global _held
    if _held is not None or not _in_main_thread():
        yield
        return
    held: list = []
    previous = {s: signal.signal(s, lambda signum, frame: held.append(signum)) for s in (signal.SIGINT, signal.SIGTERM)}
    _held = held
    try:
        yield
    finally:
        _held = None
        for s, handler in previous.items():
            signal.signal(s, handler)
    if held:
        raise (Terminated if signal.SIGTERM in held else KeyboardInterrupt)(*([done] if done else []))
