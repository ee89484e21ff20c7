"""Progress of long jobs (training, demo collection): a live bar on a terminal, plain lines elsewhere.

On a terminal a ``tqdm`` bar shows the count and the time spent, with the job's own status
after it (its rate and time left, which the job computes from its steady state: a first
chunk that compiles would make tqdm's own estimate wrong for a long while; return, ...).
When the stream is not a terminal (CI logs, ``nohup``, a pipe) every update is one complete
line instead, so logs stay readable and greppable. ``MJXRL_PROGRESS=bar|lines|auto``
overrides the choice (default ``auto``).
"""

from __future__ import annotations

import os
import sys
from typing import IO

MODES = ("auto", "bar", "lines")


def _mode(stream: IO[str]) -> str:
    mode = os.environ.get("MJXRL_PROGRESS", "auto").strip().lower() or "auto"
    if mode not in MODES:
        raise ValueError(f"MJXRL_PROGRESS={mode!r} is not a progress mode; valid: {', '.join(MODES)}")
    if mode == "auto":
        return "bar" if getattr(stream, "isatty", lambda: False)() else "lines"
    return mode


class Progress:
    """One job's progress towards ``total`` (in ``unit``), shown on ``stream`` (default stderr).

    ``update(done, line, status)``: with a bar, ``done`` moves it and ``status`` is shown after
    it; as lines, ``line`` is printed whole. ``write(text)`` prints a message without breaking
    the bar. ``enabled=False`` shows nothing (``--quiet``).
    """

    def __init__(self, total: int, desc: str, unit: str = "steps", stream: IO[str] | None = None,
                 enabled: bool = True):
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self._bar = None
        if enabled and _mode(self.stream) == "bar":
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=desc, unit=unit, unit_scale=True, file=self.stream,
                             dynamic_ncols=True, bar_format="{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} "
                             "{unit} [{elapsed}]{postfix}")

    @property
    def is_bar(self) -> bool:
        """Whether a live bar (not lines) is shown."""
        return self._bar is not None

    def update(self, done: int, line: str, status: str = "") -> None:
        """Record that ``done`` units are complete (see the class docstring)."""
        if not self.enabled:
            return
        if self._bar is None:
            print(line, file=self.stream, flush=True)
            return
        self._bar.set_postfix_str(status, refresh=False)
        self._bar.update(max(0, done - self._bar.n))
        self._bar.refresh()

    def write(self, text: str) -> None:
        """Print a message (above the bar, if one is shown)."""
        if not self.enabled:
            return
        if self._bar is None:
            print(text, file=self.stream, flush=True)
        else:
            self._bar.write(text, file=self.stream)

    def close(self) -> None:
        """End the bar (a no-op for lines)."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
