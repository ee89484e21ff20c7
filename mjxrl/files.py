"""Atomic file writes: every file mjxrl writes appears whole or not at all.

A write goes to a hidden temporary file in the same folder, is flushed to disk and then
renamed over the target (a rename within one filesystem is atomic), so a reader, a crash
or a full disk never sees a partial file. OS errors (a full disk, a read-only folder)
become one :class:`WriteError` naming the path, with the temporary file removed.
"""

from __future__ import annotations

import errno
import json
import os
import pathlib
from typing import IO, Any, Callable

# where mjxrl caches what it computes once per model (expert calibrations, demonstrations)
CACHE = pathlib.Path(os.environ.get("MJXRL_CACHE", pathlib.Path.home() / ".cache" / "mjxrl"))


class WriteError(OSError):
    """A file could not be written; the message names the path, the cause and the fix."""


def describe(exc: OSError, path: str | os.PathLike) -> str:
    """One line for an OS error while writing ``path``, with what to do about it."""
    cause = exc.strerror or str(exc)
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        fix = "free disk space (or choose a folder on another disk) and run again"
    elif exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        fix = "choose a folder you can write to"
    else:
        fix = "check the folder and run again"
    return f"could not write {path}: {cause}; {fix}"


def write_error(exc: OSError, path: str | os.PathLike) -> WriteError:
    """``exc`` as a :class:`WriteError` whose message is :func:`describe`'s line (same ``errno``)."""
    err = WriteError(describe(exc, path))
    err.errno = exc.errno
    return err


def write_atomic(path: str | os.PathLike, write: Callable[[IO], None], binary: bool = False) -> pathlib.Path:
    """Write ``path`` through ``write(file)`` atomically (module docstring); returns the path.

    Raises:
      WriteError: the OS refused (disk full, permissions, ...); ``path`` is left as it was.
    """
    path = pathlib.Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb" if binary else "w", **({} if binary else {"newline": ""})) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise write_error(exc, path) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def write_text(path: str | os.PathLike, text: str) -> pathlib.Path:
    """Write ``text`` to ``path`` atomically."""
    return write_atomic(path, lambda f: f.write(text))


def write_json(path: str | os.PathLike, obj: Any) -> pathlib.Path:
    """Write ``obj`` as indented, key-sorted JSON to ``path`` atomically."""
    return write_text(path, json.dumps(obj, indent=2, sort_keys=True))
