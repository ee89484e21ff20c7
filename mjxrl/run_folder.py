"""A run folder belongs to one run: refusing or moving aside an existing run, and Ctrl-C
that stops training only after the chunk in flight and its checkpoint."""

from __future__ import annotations

import contextlib
import pathlib
import signal
import sys
import threading
import time
from typing import Callable, Iterator


@contextlib.contextmanager
def deferred_interrupts() -> Iterator[Callable[[], bool]]:
    """While training: the first Ctrl-C (SIGINT) lets the chunk in flight finish, its
    checkpoint be written and then stops (``KeyboardInterrupt``); a second one stops at once."""
    hits: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield lambda: False
        return

    def handler(signum, frame):
        if hits:
            raise KeyboardInterrupt
        hits.append(signum)
        print("\nmjxrl: stopping after this chunk and its checkpoint (Ctrl-C again to stop now)", file=sys.stderr,
              flush=True)

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield lambda: bool(hits)
    finally:
        signal.signal(signal.SIGINT, previous)


def claim(out: pathlib.Path, overwrite: bool) -> None:
    """Refuse (or, with ``overwrite``, move aside) a folder that already holds a run."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file, not a folder; pass a folder for the run")
    if not (out / "config.json").exists() and not (out / "checkpoints").exists():
        return
    if not overwrite:
        raise ValueError(f"{out} already holds a run; continue it with `mjxrl train --resume {out}`, "
                         "or pass --overwrite to move it aside and start again")
    aside = out.with_name(f"{out.name}.old-{time.strftime('%Y%m%d-%H%M%S')}")
    out.rename(aside)
    print(f"mjxrl: moved the previous run in {out} to {aside}", file=sys.stderr, flush=True)
