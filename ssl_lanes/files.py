"""Atomic outputs: files and folders are built under a temporary name beside the target and
renamed onto it only when complete, so a reader (or a rerun after `kill -9`) sees the complete old
or the complete new output, never a mix.

- `atomic_write*`: one file, temp file + `os.replace`.
- `atomic_folder`: a whole folder (a shard split, the maneuver labels, the synthetic root),
  built under `.NAME.tmp-PID` and swapped in. On Linux the swap is one `renameat2(RENAME_EXCHANGE)`
  call: the path holds the old folder until the instant it holds the new one. Elsewhere (or on a
  filesystem without it) the old folder is first renamed to `.NAME.old-PID`; a run killed between
  the two renames leaves the path absent for that instant, and the next run puts the old folder
  back before it starts.
- `output_lock`: one writer per output. An exclusive `fcntl` lock on `.NAME.lock` beside the
  output; a second writer exits with one line naming the holder. The kernel drops the lock when
  its holder dies, however it dies.
- Debris (`.NAME.tmp-PID`, `.NAME.old-PID`, `.NAME.PID.HEX.tmp`) is removed by the next writer
  of the same output, and only when process PID is dead.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import json
import os
import re
import shutil
import signal
import socket
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import BinaryIO

from .errors import OutputBusy, OutputError

#: Environment variable naming a point at which the process kills itself with SIGKILL (tests
#: inject faults with it; see `failpoint`).
FAILPOINT_ENV = "SSL_LANES_FAILPOINT"


def make_parent(path: str | Path) -> Path:
    """Create the parent folders of output `path`; `OutputError` (one line) when a file stands
    where one of them must be."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        blocker = next((a for a in reversed(path.parents) if a.exists() and not a.is_dir()),
                       path.parent)
        raise OutputError(path, f"cannot write it: {blocker} is a file, not a folder") from None
    return path


def file_output(path: str | Path) -> Path:
    """`path` checked as a file output: `OutputError` when it is a folder or a file stands where
    one of its parent folders must be; the parents are created."""
    path = Path(path)
    if path.is_dir():
        raise OutputError(path, "is a folder; name a file to write")
    return make_parent(path)


def temp_path(path: Path) -> Path:
    """A fresh temp name beside `path` (`.NAME.PID.HEX.tmp`, which `remove_debris` knows)."""
    return path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex}.tmp")


class AtomicFile:
    """A file written over many calls (a streaming writer), then renamed onto `path` by
    `commit()` or removed by `abort()`; until then `path` keeps its old content, if any."""

    def __init__(self, path: str | Path) -> None:
        self.path = file_output(path)
        self.tmp = temp_path(self.path)
        # "xb": unlike mkstemp, honours the umask (no 0600 files)
        self.file: BinaryIO = open(self.tmp, "xb")  # noqa: SIM115 - closed by commit / abort

    def commit(self) -> Path:
        self.file.close()
        os.replace(self.tmp, self.path)
        return self.path

    def abort(self) -> None:
        self.file.close()
        self.tmp.unlink(missing_ok=True)


def atomic_write(path: str | Path, write: Callable[[BinaryIO], object]) -> Path:
    """Call `write(binary_file)` on a temp file beside `path`, then rename it onto `path`."""
    out = AtomicFile(path)
    try:
        write(out.file)
        return out.commit()
    except BaseException:
        out.abort()  # also when the rename fails: no temp file is left behind
        raise


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    return atomic_write(path, lambda f: f.write(data))


def atomic_write_json(path: str | Path, obj: object) -> Path:
    """Deterministic JSON: sorted keys, 2-space indent, trailing newline, no NaN."""
    text = json.dumps(obj, indent=2, sort_keys=True, allow_nan=False) + "\n"
    return atomic_write_bytes(path, text.encode())


def failpoint(name: str) -> None:
    """SIGKILL this process here when `$SSL_LANES_FAILPOINT` names this point (fault injection).

    Points: `folder-built` (new folder complete, old one untouched), `folder-swapped` (new folder
    in place, old one not yet removed), `folder-moved-aside` (fallback swap: old folder renamed
    away, new one not yet in place).
    """
    if os.environ.get(FAILPOINT_ENV) == name:
        os.kill(os.getpid(), signal.SIGKILL)


def pid_alive(pid: int) -> bool:
    """Whether process `pid` exists on this machine (a zombie or another user's counts as alive)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _debris(path: Path) -> Iterator[tuple[Path, str, int]]:
    """(entry, kind, owner pid) of every temp entry this module leaves beside `path`."""
    name = re.escape(path.name)
    pattern = re.compile(rf"\.{name}\.(?:(tmp|old)-(\d+)|(\d+)\.[0-9a-f]{{32}}\.tmp)")
    if not path.parent.is_dir():
        return
    for entry in sorted(path.parent.iterdir()):
        m = pattern.fullmatch(entry.name)
        if m:
            yield entry, m.group(1) or "file", int(m.group(2) or m.group(3))


def _remove(entry: Path) -> None:
    if entry.is_dir() and not entry.is_symlink():
        shutil.rmtree(entry, ignore_errors=True)
    else:
        entry.unlink(missing_ok=True)


def remove_debris(path: str | Path) -> list[Path]:
    """Remove what killed writers of `path` left beside it; restore a folder moved aside.

    Only entries whose owner process is dead are touched. When `path` is missing and a dead
    writer's `.NAME.old-PID` exists (killed between the two renames of a fallback swap), that
    complete old folder is renamed back first. Returns the entries removed.
    """
    path = Path(path)
    removed = []
    for entry, kind, pid in _debris(path):
        if pid_alive(pid) and pid != os.getpid():
            continue
        if kind == "old" and not path.exists():
            os.rename(entry, path)
            continue
        _remove(entry)
        removed.append(entry)
    return removed


@contextlib.contextmanager
def output_lock(path: str | Path) -> Iterator[Path]:
    """Hold the exclusive lock of output `path` (`.NAME.lock` beside it) for the block.

    Raises `OutputBusy` naming the holder (pid, host, start time, command) when another process
    holds it. Without `fcntl` (Windows) the block runs unlocked.
    """
    path = make_parent(path)
    lock = path.with_name(f".{path.name}.lock")
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield lock
        return
    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise
            holder = os.pread(fd, 4096, 0).decode("utf-8", "replace").strip() or "unknown pid"
            raise OutputBusy(path, holder) from None
        command = " ".join(os.path.basename(a) if i == 0 else a for i, a in enumerate(sys.argv))
        text = (f"pid {os.getpid()} on {socket.gethostname()} since "
                f"{time.strftime('%Y-%m-%d %H:%M:%S')}: {command[:300]}")
        os.ftruncate(fd, 0)
        os.pwrite(fd, text.encode(), 0)
        try:
            yield lock
        finally:
            os.ftruncate(fd, 0)
    finally:
        os.close(fd)  # closing the descriptor releases the lock


def _exchange(a: Path, b: Path) -> bool:
    """Swap the entries `a` and `b` in one step (Linux renameat2); False where unsupported."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EPERM):
        return False
    raise OSError(err, os.strerror(err), str(b))


def replace_folder(new: str | Path, path: str | Path) -> None:
    """Put folder `new` at `path`, so that `path` never holds a mix of old and new files."""
    new, path = Path(new), Path(path)
    failpoint("folder-built")
    if not path.exists() and not path.is_symlink():
        os.rename(new, path)
        return
    if _exchange(new, path):  # `new` now holds the old folder
        failpoint("folder-swapped")
        _remove(new)
        return
    old = path.with_name(f".{path.name}.old-{os.getpid()}")
    os.rename(path, old)
    failpoint("folder-moved-aside")
    os.rename(new, path)
    failpoint("folder-swapped")
    _remove(old)


@contextlib.contextmanager
def atomic_folder(path: str | Path) -> Iterator[Path]:
    """Build the folder `path` as one unit: yields an empty temp folder to fill.

    Takes the output's lock for the whole build, removes dead writers' debris, and on success
    swaps the temp folder in (`replace_folder`); on any exception it is removed and `path` is left
    as it was.
    """
    path = Path(path)
    with output_lock(path):
        remove_debris(path)
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        _remove(tmp)
        tmp.mkdir()
        try:
            yield tmp
        except BaseException:
            _remove(tmp)
            raise
        replace_folder(tmp, path)
