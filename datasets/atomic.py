"""Atomic file writes, temp-file hygiene, the dataset lock and the write fence.

A file of a dataset appears under its final name only when its full content is on disk: it
is written to a temporary sibling (same directory, so :func:`os.replace` is an atomic
rename), flushed with ``fsync`` and renamed; the directory is then synced so the rename
itself survives a power loss. A failed write (full disk, quota, permissions, a kill) leaves
at most a temporary file whose name carries :data:`TEMP_MARK`; the writer removes those
on the next run and on every error it sees itself.

Every :class:`OSError` is turned into a :class:`~lunarsim.errors.OutputError` that names the
file and says what went wrong in words (``no space left on device``...).

One writer per dataset: :class:`DirLock` is an exclusive ``flock`` on the dataset directory
itself, held by the process that runs ``generate``. Its helpers (pool or Dask workers) do not
hold it, so every rename they make into the dataset is *fenced* by the holder's identity
(:class:`WriteFence`): the holder writes a fresh random token into ``<work>/owner`` when it
takes the dataset over, and a writer renames a file into place only while holding a shared
``flock`` on the work folder *and* finding its own token there *and* seeing the holder process
alive. A takeover takes the work folder's lock exclusively before it writes its token, so a
rename is never in flight across it: a worker orphaned by ``kill -9`` of its parent, or left
from an earlier run, stops writing (:class:`FencedOut`) instead of mixing old frames in.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import logging
import os
import secrets
import socket
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from lunarsim.errors import OutputError

log = logging.getLogger(__name__)

#: Every temporary file lunarsim writes has this in its name (and nothing else has).
TEMP_MARK = ".lunarsim-tmp-"

_REASONS = {
    errno.ENOSPC: "no space left on device",
    errno.EDQUOT: "disk quota exceeded",
    errno.EACCES: "permission denied (the directory is not writable)",
    errno.EPERM: "operation not permitted (the directory is not writable)",
    errno.EROFS: "read-only file system",
    errno.ENOTDIR: "a parent of the path is a file, not a directory",
    errno.ENOENT: "the directory does not exist",
    errno.EISDIR: "the path is a directory",
    errno.EIO: "input/output error (failing disk?)",
    errno.EFBIG: "file too large for this file system",
}


def describe_os_error(e: OSError) -> str:
    """A short human description of an OSError (``no space left on device (ENOSPC)``)."""
    code = e.errno
    name = errno.errorcode.get(code, str(code)) if code is not None else "?"
    reason = _REASONS.get(code) or (e.strerror or str(e))
    return f"{reason} ({name})"


def output_error(path: str | os.PathLike, e: OSError, action: str = "write") -> OutputError:
    """The OutputError reported for an OSError while acting on ``path``."""
    return OutputError(f"cannot {action} {os.fspath(path)}: {describe_os_error(e)}")


def temp_path_for(path: Path) -> Path:
    """A fresh temporary sibling of ``path`` (same directory, unique, marked)."""
    return path.with_name(f".{path.name}{TEMP_MARK}{os.getpid()}-{secrets.token_hex(4)}")


def is_temp_name(name: str) -> bool:
    """Whether a file name is one of lunarsim's temporary files."""
    return TEMP_MARK in name


def _unlink_quiet(path: Path) -> None:
    with contextlib.suppress(OSError):
        os.unlink(path)


def fsync_dir(path: str | os.PathLike) -> None:
    """Flush a directory entry list to disk (so renames inside it are durable)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    except OSError as e:  # pragma: no cover - directory vanished
        raise output_error(path, e, "sync") from None
    try:
        os.fsync(fd)
    except OSError as e:  # some file systems refuse fsync on directories
        if e.errno not in (errno.EINVAL, errno.ENOTSUP, errno.EBADF):
            raise output_error(path, e, "sync") from None
    finally:
        os.close(fd)


def write_bytes(path: str | os.PathLike, data: bytes, *, fsync: bool = True, sync_dir: bool = True,
                fence: WriteFence | None = None) -> None:
    """Atomically replace ``path`` with ``data``.

    Parameters
    ----------
    path : path-like
        Final file name; its directory must exist.
    data : bytes
        The complete content.
    fsync : bool
        Flush the file and its directory to disk (durability across power loss). A
        crash of the process alone cannot expose a partial file either way.
    fence : WriteFence, optional
        Rename only while this writer still holds the dataset (:meth:`WriteFence.hold`).

    Raises
    ------
    OutputError
        Full disk, unwritable directory...; the temporary file is removed first.
    FencedOut
        The fence says this writer no longer holds the dataset (nothing is written).
    """
    path = Path(path)
    tmp = temp_path_for(path)
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o644)
        try:
            view = memoryview(data)
            while view:
                n = os.write(fd, view)
                view = view[n:]
            if fsync:
                os.fsync(fd)
        finally:
            os.close(fd)
        with fence.hold() if fence is not None else contextlib.nullcontext():
            os.replace(tmp, path)
    except FencedOut:
        _unlink_quiet(tmp)
        raise
    except OSError as e:
        _unlink_quiet(tmp)
        raise output_error(path, e) from None
    except BaseException:
        _unlink_quiet(tmp)
        raise
    if fsync and sync_dir:
        fsync_dir(path.parent)


def make_dirs(path: str | os.PathLike) -> Path:
    """``mkdir -p`` with errors reported as OutputError."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise OutputError(f"cannot create directory {path}: a file of that name exists") from None
    except OSError as e:
        raise output_error(path, e, "create directory") from None
    return path


def remove_temp_files(root: str | os.PathLike) -> list[Path]:
    """Delete every lunarsim temporary file below ``root``; return what was removed."""
    removed = []
    for dirpath, _dirs, files in os.walk(root):
        for name in files:
            if is_temp_name(name):
                p = Path(dirpath) / name
                _unlink_quiet(p)
                removed.append(p)
    if removed:
        log.info("removed %d stale temporary file(s) below %s", len(removed), root)
    return removed


class DirLock:
    """An exclusive ``flock`` on the dataset directory itself: one writer per dataset at a time.

    Locking the directory rather than a file inside it needs no file of its own: the lock
    holds across ``--force`` clearing the directory and across the removal of the work folder
    when the dataset is finished. The kernel drops it when the holder dies (even by
    ``kill -9``), so a stale lock never blocks a resume. The descriptor is not inherited by
    child processes.
    """

    def __init__(self, directory: str | os.PathLike, what: str = "dataset"):
        self.path = Path(directory)
        self.what = what
        self._fd: int | None = None

    def __enter__(self) -> DirLock:
        try:
            fd = os.open(self.path, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        except OSError as e:
            raise output_error(self.path, e, "lock") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise OutputError(
                f"{self.path}: another lunarsim process is writing this {self.what}; wait for it "
                "or stop it first"
            ) from None
        except OSError as e:
            os.close(fd)
            raise output_error(self.path, e, "lock") from None
        self._fd = fd
        return self

    def __exit__(self, *exc) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


# --------------------------------------------------------------------------- write fence

OWNER_NAME = "owner"


class FencedOut(OutputError):
    """This writer no longer holds the dataset: it was taken over by another run, finished,
    or the process that holds it is gone. Nothing was written."""


@contextlib.contextmanager
def _dir_flock(path: Path, op: int) -> Iterator[None]:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    try:
        fcntl.flock(fd, op)
        yield
    finally:
        os.close(fd)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, another user's
        return True
    return True


@dataclass(frozen=True)
class WriteFence:
    """The identity of the run that holds a dataset, checked before every rename.

    Picklable (it travels with the frame tasks to worker processes).

    Attributes
    ----------
    work_dir : str
        The dataset's work folder (``<dataset>/.lunarsim``), holding ``owner``.
    token : str
        Random token of the holding run.
    pid : int
        Process id of the holder (the ``generate`` process).
    host : str
        Its host name (the pid is checked only on the same host).
    """

    work_dir: str
    token: str
    pid: int
    host: str

    @classmethod
    def take_over(cls, work_dir: str | os.PathLike, *, fsync: bool = True) -> WriteFence:
        """Make the calling process (which holds the :class:`DirLock`) the only writer.

        Waits for renames of other writers in flight (they hold the work folder's lock
        shared, for microseconds), then records a new token: from then on every other
        writer's check fails.
        """
        work = make_dirs(work_dir)
        fence = cls(str(work), secrets.token_hex(16), os.getpid(), socket.gethostname())
        owner = {"token": fence.token, "pid": fence.pid, "host": fence.host}
        with _dir_flock(work, fcntl.LOCK_EX):
            write_bytes(work / OWNER_NAME, json.dumps(owner).encode(), fsync=fsync)
        return fence

    def retire(self) -> None:
        """Before the holder removes the work folder: no writer may rename any more."""
        with contextlib.suppress(FileNotFoundError), _dir_flock(Path(self.work_dir), fcntl.LOCK_EX):
            _unlink_quiet(Path(self.work_dir) / OWNER_NAME)

    def check(self) -> None:
        """Raise :class:`FencedOut` unless this writer still holds the dataset."""
        dataset = Path(self.work_dir).parent
        try:
            owner = json.loads((Path(self.work_dir) / OWNER_NAME).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            owner = None
        if not isinstance(owner, dict) or owner.get("token") != self.token:
            raise FencedOut(
                f"{dataset}: this writer no longer holds the dataset (another run took it over or "
                "it was finished); not writing"
            )
        if self.host == socket.gethostname() and not _alive(self.pid):
            raise FencedOut(
                f"{dataset}: the lunarsim process that holds the dataset (pid {self.pid}) is gone; "
                "not writing without it (finish with lunarsim generate --resume)"
            )

    @contextlib.contextmanager
    def hold(self) -> Iterator[None]:
        """Shared lock of the work folder and :meth:`check`: what runs inside cannot overlap
        a takeover."""
        try:
            fd = os.open(self.work_dir, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        except FileNotFoundError:
            raise FencedOut(f"{Path(self.work_dir).parent}: the work folder is gone (the dataset was "
                            "finished or replaced); not writing") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_SH)
            self.check()
            yield
        finally:
            os.close(fd)
