"""Claims on the files a command writes, so that nothing is lost to a race.

    out = Output("r.h5", overwrite=False)   # at the start: locks r.h5.lock, notes what is at r.h5
    ...                                     # the run
    out.commit(tmp)                         # the finished file (in r.h5's folder) moves to r.h5
    out.release()

The rule (docs/interface.md, "Results"): the results move onto their name by one rename, and
only onto what was there when the command started: nothing, or with `overwrite` the file seen
then. A file that appeared there during the run, or that changed, is never replaced: the
results are kept beside it under a new name (`r.kept-1.h5`) and the command fails with one
line naming both (OutputError, exit status 2). The lock (`PATH.lock`, an `fcntl.flock` held for
the whole command, released by the kernel if the process dies) makes a second command writing
the same path refuse at its start. Standard library only.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
from pathlib import Path

__all__ = ["OutputError", "PathLock", "Output", "identity"]


class OutputError(Exception):
    """A file cannot be written as the rule says (one line: path, reason, what is allowed)."""


def identity(path) -> tuple | None:
    """What tells one file at `path` from another (device, inode, size, mtime); None: nothing."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None
    return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)


def fsync_folder(folder) -> None:
    """Make a rename in `folder` durable (where the file system lets a folder be opened)."""
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


class PathLock:
    """An exclusive lock on `path` for one process: `path.lock`, flock-ed. Raises OutputError at
    once if another process holds it."""

    def __init__(self, path, flag: str = "--out"):
        self.path = Path(str(path) + ".lock")
        while True:
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as e:
                raise OutputError(
                    f"{flag} {path}: cannot make its lock file {self.path} ({e.strerror or type(e).__name__}); "
                    "allowed: a path in a writable folder"
                ) from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as e:
                os.close(fd)
                if e.errno not in (errno.EAGAIN, errno.EACCES):
                    raise
                raise OutputError(
                    f"{flag} {path} is being written by another jaxchute command (it holds {self.path}); "
                    "allowed: another file name, or wait until that command ends"
                ) from None
            # the lock file may have been removed (and made again) by its last holder between our
            # open and our flock: hold the lock only on the file that has the name now
            now = identity(self.path)
            if now is not None and now[:2] == _fd_identity(fd):
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self.fd = fd

    def release(self) -> None:
        """Remove the lock file, then let go of the lock (idempotent)."""
        if self.fd is None:
            return
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        os.close(self.fd)
        self.fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()
        return False


def _fd_identity(fd) -> tuple:
    st = os.fstat(fd)
    return (st.st_dev, st.st_ino)


def kept_name(path: Path) -> Path:
    """The first free name `STEM.kept-K.SUFFIX` beside `path` (K = 1, 2, ...), e.g. r.kept-1.h5."""
    k = 1
    while True:
        candidate = path.with_name(f"{path.stem}.kept-{k}{path.suffix}")
        if not os.path.lexists(candidate):
            return candidate
        k += 1


def _keep(tmp, path: Path) -> Path:
    """Move the finished file `tmp` to a free sibling name of `path` without replacing anything."""
    while True:
        kept = kept_name(path)
        try:
            os.link(tmp, kept)  # fails if the name was taken meanwhile
        except FileExistsError:
            continue
        except OSError:  # no hard links on this file system: a rename onto the name just checked
            os.replace(tmp, kept)
            return kept
        os.unlink(tmp)
        return kept


class Output:
    """A results file the command will write at `path`: locked (PathLock) and what is there
    noted, from the start of the command (`overwrite`: a file there may be replaced)."""

    def __init__(self, path, overwrite: bool = False, flag: str = "--out"):
        self.path, self.overwrite, self.flag = Path(path), bool(overwrite), flag
        self.lock = PathLock(path, flag)
        self.seen = identity(self.path)

    def commit(self, tmp) -> Path:
        """Move the complete, fsync-ed file `tmp` (in the same folder) onto `path`, or, where the
        file there is not the one seen at the start, keep it beside and raise OutputError."""
        folder = self.path.parent
        if identity(self.path) == self.seen and (self.seen is None or self.overwrite):
            if self.seen is None:
                try:
                    os.link(tmp, self.path)  # atomic, and never onto a file that appeared just now
                    os.unlink(tmp)
                    fsync_folder(folder)
                    return self.path
                except FileExistsError:
                    pass  # one appeared between the check and the link: refused below
                except OSError:  # no hard links here (some network and FUSE file systems)
                    os.replace(tmp, self.path)
                    fsync_folder(folder)
                    return self.path
            else:
                os.replace(tmp, self.path)
                fsync_folder(folder)
                return self.path
        kept = _keep(tmp, self.path)
        fsync_folder(folder)
        what = "appeared" if self.seen is None else "changed"
        raise OutputError(
            f"{self.flag} {self.path}: a file {what} there during the run and is not replaced; "
            f"the results are in {kept}; allowed: a path no other program writes meanwhile"
        )

    def release(self) -> None:
        self.lock.release()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()
        return False
