"""Run directories a user can trust: one writer at a time, and nothing read back runs code.

Every command that writes a directory (``clfd train``, ``rl``, ``reproduce``,
``import-videos``, ``export-lerobot``) holds :func:`exclusive` on it while it writes: a second
command on the same directory is refused at once, naming the holder's PID. The lock is an
``flock`` on ``DIR/.clfd-lock``, which the kernel releases when its holder exits, however it
exits: a writer killed with SIGKILL never blocks the next one.

Run directories are shared between people, so what a command reads back from one is plain
data: JSON (:func:`read_json`), tensors (:func:`load_tensors`, ``torch.load(weights_only=True)``)
or arrays (:func:`load_arrays`, ``np.load(allow_pickle=False)``). A file that is anything else
(a pickle that would build an object or run code, a truncated file, JSON of the wrong shape)
is refused with one :class:`clfd.DataError` naming it, before anything in it is used.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import pathlib
import pickle
import shutil
import stat
from collections.abc import Iterator
from typing import Any

import numpy as np

from clfd import DataError, inputs

__all__ = [
    "LOCK_NAME",
    "exclusive",
    "load_arrays",
    "load_tensors",
    "one_line",
    "open_new",
    "read_cache",
    "read_json",
    "read_text",
    "refuse_other_settings",
    "write_json",
    "write_text",
    "writing",
]

LOCK_NAME = ".clfd-lock"

# Directories this process holds, by resolved path: a command that calls another on the same
# directory (reproduce's run() and reproduce()) takes it again without refusing itself.
_held: dict[pathlib.Path, tuple[int, int]] = {}  # path -> (fd, depth)


@contextlib.contextmanager
def exclusive(directory: str | os.PathLike[str], command: str) -> Iterator[pathlib.Path]:
    """Holds ``directory`` (made if missing) for this process while the block runs. A
    directory it made and the block left empty is removed again.

    Raises:
        DataError: another process holds it (the message names its PID and command), or the
            lock file is not a regular file (a planted symlink or FIFO).
    """
    directory = pathlib.Path(directory)
    created = not directory.exists()
    directory.mkdir(parents=True, exist_ok=True)
    key = directory.resolve()
    if key in _held:
        fd, depth = _held[key]
        _held[key] = (fd, depth + 1)
        try:
            yield directory
        finally:
            fd, depth = _held[key]
            _held[key] = (fd, depth - 1)
        return
    path = directory / LOCK_NAME
    try:
        # O_NOFOLLOW: a symlink planted as the lock is refused, never followed and truncated.
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK, 0o644)
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise DataError(f"{path} is a symbolic link; clfd's lock file never is") from None
        raise
    try:
        if not _is_regular(fd):
            raise DataError(f"{path} is not a regular file; clfd's lock file always is")
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode("utf-8", "replace").strip() or "unknown"
            raise DataError(
                f"{directory} is being written by another process ({holder}); wait for it "
                "to finish, or use another --out"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()}, {command}\n".encode(), 0)
    except BaseException:
        os.close(fd)
        raise
    _held[key] = (fd, 1)
    try:
        yield directory
    finally:
        del _held[key]
        # A command refused before it wrote anything leaves no trace: the directory it made
        # for its lock goes again (unlinked while still held, so no one else can take it).
        if created and directory.is_dir() and [p.name for p in directory.iterdir()] == [LOCK_NAME]:
            path.unlink()
            directory.rmdir()
        os.close(fd)  # releases the flock; a lock file left behind is empty of meaning


def _is_regular(fd: int) -> bool:
    return stat.S_ISREG(os.fstat(fd).st_mode)


def read_text(path: str | os.PathLike[str]) -> str:
    """A text file clfd wrote (a CSV or JSON-lines log), as UTF-8.

    Raises:
        FileNotFoundError: no such file.
        DataError: not a regular file, or not UTF-8 text.
    """
    path = pathlib.Path(path)
    _check_regular(path)
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise DataError(f"{path} is not UTF-8 text ({e}); it was not written by clfd") from None


def read_json(path: str | os.PathLike[str], kind: type = dict) -> Any:
    """The JSON value in ``path``, which must be a ``kind`` (a dict unless told).

    Raises:
        FileNotFoundError: no such file.
        DataError: not a regular file, not UTF-8 JSON, or not a ``kind``.
    """
    path = pathlib.Path(path)
    try:
        value = json.loads(read_text(path))
    except json.JSONDecodeError as e:
        raise DataError(f"{path} is not JSON ({e}); it was not written by clfd") from None
    except RecursionError:
        raise DataError(f"{path} nests too deep to be a file clfd wrote") from None
    if not isinstance(value, kind):
        raise DataError(
            f"{path} holds a JSON {type(value).__name__}, not the {kind.__name__} clfd writes"
        )
    return value


def read_cache(path: str | os.PathLike[str], format: int) -> dict[str, Any] | None:
    """A result clfd cached (a JSON dict with ``"format": format``), or None where the file is
    missing, unreadable or of another format: a cache is derived data, so it is recomputed
    rather than refused."""
    try:
        value = read_json(path)
    except (FileNotFoundError, DataError):
        return None
    return value if value.get("format") == format else None


@contextlib.contextmanager
def writing(path: str | os.PathLike[str], after: str = "free space and rerun") -> Iterator[None]:
    """Says so, naming ``path``, when a write in the block fails because the disk is full
    (zipfile, ffmpeg and torch report it without the file, torch as "unexpected pos")."""
    try:
        yield
    except (OSError, RuntimeError) as e:
        path = pathlib.Path(path)
        folder = next((p for p in (path, *path.parents) if p.exists()), pathlib.Path("."))
        free = shutil.disk_usage(folder).free
        if getattr(e, "errno", None) == errno.ENOSPC or free < 64 << 20:
            raise OSError(
                errno.ENOSPC, f"the disk is full writing {path} ({free >> 20} MiB free); {after}"
            ) from None
        raise


def open_new(path: str | os.PathLike[str], mode: str = "wb", **kwargs: Any) -> Any:
    """Opens a temporary file clfd is about to fill: whatever is at ``path`` (a killed run's
    leftover, or a link planted in a directory someone sent you) is removed first, and the
    file is created exclusively (``O_EXCL``), so nothing is ever written through a link."""
    path = pathlib.Path(path)
    path.unlink(missing_ok=True)
    return open(path, mode.replace("w", "x"), **kwargs)


def write_text(path: str | os.PathLike[str], text: str) -> None:
    """Writes ``text`` through a temporary file renamed over ``path``: a kill never leaves
    half a file, and a link planted at ``path`` is replaced, not written through."""
    path = pathlib.Path(path)
    tmp = path.with_name(path.name + ".partial")
    with open_new(tmp, "w", encoding="utf-8") as f:
        f.write(text)
    os.replace(tmp, path)


def write_json(path: str | os.PathLike[str], value: Any) -> None:
    """Writes ``value`` as indented JSON (:func:`write_text`)."""
    write_text(path, json.dumps(value, indent=2))


def load_tensors(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A dict of tensors and plain values saved with ``torch.save``, read with
    ``weights_only=True``: a pickle that would build any other object is refused unrun.

    Raises:
        FileNotFoundError: no such file.
        DataError: not a regular file, truncated, or holding anything but tensors and plain
            data in a dict.
    """
    import torch

    path = pathlib.Path(path)
    _check_regular(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        raise DataError(
            f"{path} holds objects other than tensors and plain data; refused without running "
            f"them (clfd never writes such a file): {one_line(e)}"
        ) from None
    except Exception as e:  # torch raises several types for truncated or foreign files
        raise DataError(f"{path} is unreadable ({one_line(e)})") from None
    if not isinstance(state, dict):
        raise DataError(f"{path} holds a {type(state).__name__}, not the dict clfd writes")
    return state


def load_arrays(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """Every array of an ``.npz``, read with ``allow_pickle=False`` (object arrays refused).

    Raises:
        FileNotFoundError: no such file.
        DataError: not a regular file, truncated, not an npz, or holding object arrays.
    """
    path = pathlib.Path(path)
    _check_regular(path)
    try:
        with np.load(path, allow_pickle=False) as saved:
            if not hasattr(saved, "files"):
                raise DataError(f"{path} is a single array, not the .npz archive clfd writes")
            return {key: saved[key] for key in saved.files}
    except DataError:
        raise
    except ValueError as e:
        if "allow_pickle" in str(e):
            raise DataError(
                f"{path} holds object arrays (pickles); refused without loading them (clfd "
                "never writes such a file)"
            ) from None
        raise DataError(f"{path} is unreadable ({e})") from None
    except (OSError, EOFError, KeyError) as e:
        if isinstance(e, FileNotFoundError):
            raise
        raise DataError(f"{path} is unreadable ({e})") from None
    except Exception as e:  # zipfile.BadZipFile and friends
        raise DataError(f"{path} is unreadable ({type(e).__name__}: {e})") from None


def refuse_other_settings(
    directory: str | os.PathLike[str],
    what: str,
    saved: dict[str, Any],
    mine: dict[str, Any],
    *,
    may_change: set[str] = frozenset(),  # type: ignore[assignment]
    shown: dict[str, str] | None = None,
) -> None:
    """The one resume check of every command that resumes (``clfd train``, ``rl``,
    ``import-videos``): raises DataError naming each setting in which ``mine`` differs from
    ``saved`` (what the directory's first run recorded), except those in ``may_change``.
    ``shown`` gives the words for a setting too long to print (``sequences``)."""
    changed = {
        k: (saved.get(k), mine.get(k))
        for k in {**saved, **mine}
        if k not in may_change and saved.get(k) != mine.get(k)
    }
    if changed:
        words = shown or {}
        detail = ", ".join(
            words.get(k, f"{k}: {a!r} -> {b!r}") for k, (a, b) in sorted(changed.items())
        )
        raise DataError(
            f"{directory} holds {what} with other settings ({detail}); use another --out or "
            "delete the directory"
        )


def one_line(error: BaseException) -> str:
    """An exception's message on one line (torch's state-dict errors run to dozens)."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    text = " ".join(lines) or type(error).__name__
    return text if len(text) <= 300 else text[:297] + "..."


def _check_regular(path: pathlib.Path) -> None:
    """Refuses FIFOs, devices and directories before opening (a FIFO would hang the read)."""
    if not path.exists():
        raise FileNotFoundError(errno.ENOENT, "No such file or directory", str(path))
    inputs.regular_file(path)
