"""Atomic file output: a file the project writes is complete or absent, never half-written.

It also decides what an output may replace: :func:`check_replaceable` accepts only what the
project's tools themselves write (a rosbag2 directory, an MCAP, a PLY, a TUM trajectory, a JSON
side file), recognised by content, and :func:`atomic_path` never removes any other directory.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

from dsmnet_ros.errors import OutputFileError

#: what a rosbag2 directory written by rosbags / ros2 bag may hold
_BAG_DIR_SUFFIXES = (".yaml", ".mcap", ".db3", ".db3-shm", ".db3-wal", ".zstd")
OUTPUT_KINDS = ("bag", "ply", "tum", "json")


def is_rosbag2_dir(path: str | os.PathLike[str]) -> bool:
    """A directory holding a rosbag2 ``metadata.yaml`` and nothing but bag storage files."""
    p = Path(path)
    if not p.is_dir() or p.is_symlink() or not (p / "metadata.yaml").is_file():
        return False
    try:
        head = (p / "metadata.yaml").read_bytes()[:4096]
    except OSError:
        return False
    if b"rosbag2_bagfile_information" not in head:
        return False
    return all(entry.is_file() and not entry.is_symlink() and entry.name.endswith(_BAG_DIR_SUFFIXES)
               for entry in p.iterdir())


def output_kind(path: str | os.PathLike[str]) -> str | None:
    """Which of :data:`OUTPUT_KINDS` the existing ``path`` is, by its content (None: none)."""
    p = Path(path)
    if is_rosbag2_dir(p):
        return "bag"
    if not p.is_file() or p.is_symlink():
        return None
    try:
        with open(p, "rb") as fh:
            head = fh.read(65536)
    except OSError:
        return None
    if head.startswith(b"\x89MCAP"):
        return "bag"
    if head.startswith(b"ply\n") or head.startswith(b"ply\r\n"):
        return "ply"
    if head.lstrip().startswith(b"{") and p.suffix == ".json":
        return "json"
    if _looks_like_tum(head):
        return "tum"
    return None


def _looks_like_tum(head: bytes) -> bool:
    try:
        text = head.decode("ascii")
    except UnicodeDecodeError:
        return False
    lines = text.splitlines()
    if len(head) == 65536 and lines:
        lines = lines[:-1]  # the last line may be cut
    rows = 0
    for line in lines:
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        cols = line.split()
        if len(cols) != 8:
            return False
        try:
            [float(c) for c in cols]
        except ValueError:
            return False
        rows += 1
    return rows > 0 or not text.strip()


def check_replaceable(path: str | os.PathLike[str], kind: str, *, option: str = "output") -> None:
    """Raise :class:`OutputFileError` unless the existing ``path`` is a ``kind`` output that a
    tool of this project would write (so ``--overwrite`` never replaces a user's folder or file).
    A path that does not exist is fine."""
    if kind not in OUTPUT_KINDS:
        raise ValueError(f"check_replaceable: kind must be one of {OUTPUT_KINDS}, got {kind!r}")
    p = Path(path)
    if not p.exists() and not p.is_symlink():
        return
    found = output_kind(p)
    if found == kind:
        return
    what = {"bag": "a rosbag2 directory or an MCAP file", "ply": "a PLY file", "tum": "a TUM trajectory",
            "json": "a JSON file"}[kind]
    is_what = "a directory" if p.is_dir() else ("a symlink" if p.is_symlink() else "a file")
    raise OutputFileError(f"{option} {str(p)!r} exists and is {is_what} that is not {what}: "
                          "--overwrite replaces only outputs this tool writes; refusing to replace it")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only if the block succeeds.

    Works for files and directories (e.g. a rosbag2 directory): the temporary name is in the same
    directory, so the final ``os.replace`` is atomic on POSIX file systems.
    """
    final = Path(path)
    if final.is_dir() and not final.is_symlink() and not is_rosbag2_dir(final):
        raise OutputFileError(f"{str(final)!r} is a directory that is not a rosbag2 bag: refusing to replace it")
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputFileError(f"cannot create the folder of {str(final)!r}: {err.strerror or err}") from err
    if not os.access(final.parent, os.W_OK | os.X_OK):
        raise OutputFileError(f"cannot write {str(final)!r}: folder {str(final.parent)!r} is not writable")
    with deferred_signals():  # a signal here would leave the reserved name behind
        fd, tmp_name = tempfile.mkstemp(prefix=f".{final.name}.", suffix=".partial", dir=final.parent)
        os.close(fd)
        tmp = Path(tmp_name)
        tmp.unlink()  # the writer creates it (some writers refuse an existing path)
        _TEMPORARIES.add(tmp)
    try:
        yield tmp
        with deferred_signals():  # replace the old output and commit the new one as one step
            if final.is_dir() and not final.is_symlink():
                if not is_rosbag2_dir(final):  # it changed while we wrote: still never a user folder
                    raise OutputFileError(f"{str(final)!r} is a directory that is not a rosbag2 bag: "
                                          "refusing to replace it")
                shutil.rmtree(final)
            os.replace(tmp, final)
    finally:
        _TEMPORARIES.discard(tmp)
        if tmp.exists():
            if tmp.is_dir():
                shutil.rmtree(tmp, ignore_errors=True)
            else:
                tmp.unlink(missing_ok=True)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
    return Path(path)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def discard(paths: list[Path]) -> None:
    """Remove already-written outputs of a run that failed later, so none is left half-done."""
    for path in paths:
        try:
            Path(path).unlink()
        except OSError:
            pass


_critical_depth = 0
_deferred: list[Callable[[], None]] = []


@contextlib.contextmanager
def deferred_signals() -> Iterator[None]:
    """A section a signal handler must not interrupt: handlers that call :func:`defer_signal`
    have their action run when the outermost such section ends."""
    global _critical_depth
    _critical_depth += 1
    try:
        yield
    finally:
        _critical_depth -= 1
        if _critical_depth == 0 and _deferred:
            action = _deferred.pop(0)
            _deferred.clear()
            action()


def defer_signal(action: Callable[[], None]) -> bool:
    """For signal handlers: inside a :func:`deferred_signals` section, queue ``action`` (e.g.
    raising an exception) for its end and return True; elsewhere return False."""
    if _critical_depth:
        _deferred.append(action)
        return True
    return False


#: temporaries of the atomic writes in progress, so a signal handler can remove them
_TEMPORARIES: set[Path] = set()


def remove_temporaries() -> list[Path]:
    """Remove every ``.partial`` temporary of an atomic write still in progress (for signal
    handlers that end the process without unwinding: SIGTERM, SIGHUP). Returns what it removed."""
    removed = []
    for tmp in list(_TEMPORARIES):
        try:
            if tmp.is_dir() and not tmp.is_symlink():
                shutil.rmtree(tmp, ignore_errors=True)
            elif tmp.exists() or tmp.is_symlink():
                tmp.unlink()
            removed.append(tmp)
        except OSError:
            pass
        _TEMPORARIES.discard(tmp)
    return removed
