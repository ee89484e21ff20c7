"""A run folder belongs to one run: a lock held while a process trains into it, refusing
or moving aside an existing run, and interrupts (Ctrl-C, SIGTERM) that stop training only
after the chunk in flight and its checkpoint."""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import signal
import socket
import sys
import threading
import time
from typing import Callable, Iterator

from mjxrl import files

LOCK_NAME = ".lock"


class RunFolderError(ValueError):
    """The run folder cannot be used as asked (held by another process, already holds a run)."""


class Interrupted(KeyboardInterrupt):
    """Training stopped on a signal after checkpointing; ``signum`` is the signal."""

    def __init__(self, signum: int, message: str = ""):
        super().__init__(message)
        self.signum = signum


@contextlib.contextmanager
def deferred_interrupts() -> Iterator[Callable[[], int]]:
    """While training: the first Ctrl-C (SIGINT) or SIGTERM lets the chunk in flight finish,
    its checkpoint be written and then stops; a second one stops at once. Yields a function
    returning the signal received (0 for none)."""
    hits: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield lambda: 0
        return

    def handler(signum, frame):
        if hits:
            raise Interrupted(signum, "stopped at once on a second interrupt")
        hits.append(signum)
        name = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
        print(f"\nmjxrl: {name}: stopping after this chunk and its checkpoint (again to stop now)",
              file=sys.stderr, flush=True)

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield lambda: hits[0] if hits else 0
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def _holder(path: pathlib.Path) -> str:
    try:
        info = json.loads(path.read_text() or "{}")
    except (OSError, ValueError):
        return "an unknown process"
    return f"pid {info.get('pid', '?')} on {info.get('host', '?')}, started {info.get('started', '?')}"


@contextlib.contextmanager
def lock(out: pathlib.Path) -> Iterator[None]:
    """Hold ``out/.lock`` while training into ``out``: a second process is refused at once.

    The lock is an OS file lock (``flock``), so a killed process never leaves it held; a lock
    file left behind by one is reported and taken over. Released (and the file removed) on exit.

    Raises:
      RunFolderError: another live process holds the folder.
    """
    import fcntl

    if out.exists() and not out.is_dir():
        raise RunFolderError(f"--out {out} is a file, not a folder; pass a folder for the run")
    out.mkdir(parents=True, exist_ok=True)
    path = out / LOCK_NAME
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise RunFolderError(f"{out} is in use by another mjxrl run ({_holder(path)}); wait for it to finish, "
                                 "stop it, or choose another --out") from None
        # the holder may have removed the file between our open and flock: lock the file on disk
        with contextlib.suppress(FileNotFoundError):
            if os.path.samestat(os.fstat(fd), os.stat(path)):
                break
        os.close(fd)
    stale = os.fstat(fd).st_size > 0
    if stale:
        print(f"mjxrl: {out} was locked by a run that did not exit cleanly ({_holder(path)}); taking it over",
              file=sys.stderr, flush=True)
    info = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%d %H:%M:%S")}
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
    except OSError as exc:
        os.close(fd)
        raise files.write_error(exc, path) from None
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            # the path may have moved (never: claim() keeps the lock file in place)
            if os.path.samestat(os.fstat(fd), os.stat(path)):
                path.unlink()
        os.close(fd)


def claim(out: pathlib.Path, overwrite: bool) -> None:
    """Refuse (or, with ``overwrite``, move aside) a folder that already holds a run.

    Call with the folder's :func:`lock` held: the lock file stays where it is.
    """
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"--out {out} is a file, not a folder; pass a folder for the run")
    if not (out / "config.json").exists() and not (out / "checkpoints").exists():
        return
    if not overwrite:
        raise RunFolderError(f"{out} already holds a run; continue it with `mjxrl train --resume {out}`, "
                             "or pass --overwrite to move it aside and start again")
    aside = out.with_name(f"{out.name}.old-{time.strftime('%Y%m%d-%H%M%S')}")
    aside.mkdir()
    for child in out.iterdir():
        if child.name != LOCK_NAME:
            child.rename(aside / child.name)
    print(f"mjxrl: moved the previous run in {out} to {aside}", file=sys.stderr, flush=True)
