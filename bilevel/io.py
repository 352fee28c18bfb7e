"""Atomic file output, and ownership of an output directory by one process.

Every writer goes to a temporary file in the destination's directory, flushes and fsyncs
it, gives it the permissions a plain ``open`` would (``0666 & ~umask``; ``mkstemp`` makes
``0600`` files), then ``os.replace``-s it over the destination (atomic on POSIX and
Windows) and fsyncs the directory where the platform allows. Readers see the old file or
the complete new one, never a partial write.

:class:`DirectoryLock` makes an output directory belong to one command at a time.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import socket
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np

from bilevel.errors import InvalidInputError

_UMASK = os.umask(0o022)  # read the process umask (there is no getter) and restore it
os.umask(_UMASK)


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str = "wb") -> Iterator[IO[Any]]:
    """Open a temporary sibling of ``path`` for writing; move it over ``path`` on success."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with contextlib.suppress(OSError, AttributeError):
            os.fchmod(fd, 0o666 & ~_UMASK)
        with os.fdopen(fd, mode) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    with contextlib.suppress(OSError, AttributeError):  # directory fsync: POSIX only
        dfd = os.open(target.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)


def write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    with atomic_open(path, "wb") as handle:
        handle.write(data)
    return Path(path)


def write_text(path: str | os.PathLike[str], text: str) -> Path:
    return write_bytes(path, text.encode("utf-8"))


def write_json(path: str | os.PathLike[str], data: Any) -> Path:
    return write_text(path, json.dumps(data, indent=2) + "\n")


def write_npz(path: str | os.PathLike[str], **arrays: Any) -> Path:
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    return write_bytes(path, buffer.getvalue())


# ----------------------------------------------------------------------------- directory lock

try:  # POSIX: the kernel releases an flock when its holder exits, however it exits
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

#: Name of the lock file a writing command keeps in its output directory.
LOCK_NAME = ".bilevel.lock"


class DirectoryInUseError(InvalidInputError):
    """An output directory is owned by another running bilevel command."""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by another user
        return True
    except OSError:  # pragma: no cover - e.g. Windows without such a pid
        return False
    return True


def lock_holder(directory: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The owner recorded in ``directory``'s lock file (``pid``, ``host``, ``command``,
    ``started``) if that process is still running on this host, else None. Reads only; it
    never takes the lock, so it cannot get in the way of a command starting."""
    path = Path(directory) / LOCK_NAME
    try:
        owner = json.loads(path.read_text(encoding="utf-8"))
        pid = int(owner["pid"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if owner.get("host") not in (None, socket.gethostname()):
        return owner  # another machine's process: cannot check, assume it runs
    return owner if _pid_alive(pid) else None


class DirectoryLock:
    """Exclusive ownership of a directory by one process, as a lock file with the owner.

    ``with DirectoryLock(out, "bilevel run"):`` creates ``out`` if needed, takes an
    exclusive ``flock`` on ``out/.bilevel.lock`` and writes the owner (pid, host, command,
    start time) into it; a second process raises :class:`DirectoryInUseError` naming that
    owner, at once (no waiting). The lock file is removed on release. A process that is
    killed leaves the file, but the kernel has released its lock, so the next command takes
    it over; no stale lock ever blocks. Where ``flock`` is missing (Windows, some network
    file systems) the file is created exclusively instead and a stale one (its pid no longer
    runs on this host) is replaced.
    """

    def __init__(self, directory: str | os.PathLike[str], command: str = "bilevel"):
        self.directory = Path(directory)
        self.path = self.directory / LOCK_NAME
        self.command = command
        self._fd: int | None = None

    def _refuse(self, owner: dict[str, Any] | None) -> DirectoryInUseError:
        if owner:
            who = (f"{owner.get('command', 'a bilevel command')} (pid {owner.get('pid')} on "
                   f"{owner.get('host', '?')}, since {owner.get('started', '?')})")
        else:
            who = "another bilevel command"
        return DirectoryInUseError(
            str(self.directory), f"is in use by {who}; wait for it to finish or choose "
            "another output directory")

    def acquire(self) -> DirectoryLock:
        if self.directory.exists() and not self.directory.is_dir():
            raise InvalidInputError(str(self.directory), "is a file, not a directory")
        self.directory.mkdir(parents=True, exist_ok=True)
        if fcntl is None:  # pragma: no cover - Windows
            self._fd = self._acquire_exclusive_create()
        else:
            self._fd = self._acquire_flock()
        owner = {"pid": os.getpid(), "host": socket.gethostname(), "command": self.command,
                 "started": time.strftime("%Y-%m-%d %H:%M:%S")}
        os.ftruncate(self._fd, 0)
        os.write(self._fd, (json.dumps(owner) + "\n").encode("utf-8"))
        return self

    def _acquire_flock(self) -> int:
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666 & ~_UMASK)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:  # held by another process
                os.close(fd)
                raise self._refuse(_read_owner(self.path)) from None
            except OSError:  # pragma: no cover - a file system without flock (some NFS)
                os.close(fd)
                return self._acquire_exclusive_create()
            # a releasing owner unlinks the file after we opened it: then we hold a lock on
            # a file nobody else can see, so start again on the current one
            try:
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                return fd
            os.close(fd)

    def _acquire_exclusive_create(self) -> int:  # pragma: no cover - Windows, no flock
        for _ in range(2):
            try:
                return os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o666)
            except FileExistsError:
                owner = lock_holder(self.directory)
                if owner is not None:
                    raise self._refuse(owner) from None
                with contextlib.suppress(OSError):
                    os.unlink(self.path)  # stale: its process no longer runs
        raise self._refuse(_read_owner(self.path))

    def release(self) -> None:
        if self._fd is None:
            return
        with contextlib.suppress(OSError):
            os.unlink(self.path)  # while still holding the lock (see _acquire_flock)
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> DirectoryLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()


def _read_owner(path: Path) -> dict[str, Any] | None:
    try:
        owner = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None  # the owner has not written itself yet
    return owner if isinstance(owner, dict) else None
