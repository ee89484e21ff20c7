"""Run logging: ``metrics.csv``, TensorBoard event files and the ``curve.png`` plot."""

from __future__ import annotations

import csv
import math
import pathlib
from typing import Any

from mjxrl import files

LEAD = ["seed", "iteration", "env_steps", "wall_s", "steps_per_s", "episode_return", "episode_length"]


class RunLogger:
    """Appends per-chunk rows to ``metrics.csv`` and TensorBoard under ``tb/``.

    On resume, rows after the restored iteration (written after the last checkpoint by
    a run that was killed) are dropped so the CSV matches the restored state. The CSV is
    rewritten whole and atomically (:mod:`mjxrl.files`) on every chunk.
    """

    def __init__(self, out: pathlib.Path, keep_until_iteration: int = 0):
        self.path = out / "metrics.csv"
        self.rows: list[dict[str, Any]] = []
        if keep_until_iteration and self.path.exists():
            with self.path.open() as f:
                self.rows = [r for r in csv.DictReader(f) if int(float(r["iteration"])) <= keep_until_iteration]
        elif self.path.exists():
            self.path.unlink()
        self._rewrite()
        self._tb = None
        try:
            from tensorboardX import SummaryWriter

            self._tb = SummaryWriter(str(out / "tb"))
        except ImportError:  # pragma: no cover - tensorboardx is a core dependency
            pass

    def _fields(self) -> list[str]:
        keys: list[str] = []
        for r in self.rows:
            keys.extend(k for k in r if k not in keys)
        return [k for k in LEAD if k in keys] + sorted(k for k in keys if k not in LEAD)

    def _rewrite(self) -> None:
        def write(f) -> None:
            w = csv.DictWriter(f, fieldnames=self._fields(), restval="")
            w.writeheader()
            w.writerows(self.rows)

        files.write_atomic(self.path, write)

    def log(self, rows: list[dict[str, Any]]) -> None:
        """Record one chunk's rows (one per seed); on a failed write nothing is recorded."""
        # arrays (e.g. every sampled loss of a chunk) stay in memory, not in the CSV
        n = len(self.rows)
        self.rows.extend({k: v for k, v in r.items() if isinstance(v, (int, float, str))} for r in rows)
        try:
            self._rewrite()
        except files.WriteError:
            del self.rows[n:]
            raise
        if self._tb is not None:
            for r in rows:
                step = int(r["env_steps"])
                for k, v in r.items():
                    if k in ("seed", "env_steps") or not isinstance(v, (int, float)) or math.isnan(v):
                        continue
                    self._tb.add_scalar(f"seed{r['seed']}/{k}", v, step)
            self._tb.flush()

    def rewrite_last(self, rows: list[dict[str, Any]]) -> None:
        """Replace the last ``len(rows)`` rows (e.g. after attaching a final evaluation)."""
        self.rows[-len(rows) :] = [{k: v for k, v in r.items() if isinstance(v, (int, float, str))} for r in rows]
        self._rewrite()
        if self._tb is not None:
            for r in rows:
                for k, v in r.items():
                    if k.startswith("eval_") and isinstance(v, float) and not math.isnan(v):
                        self._tb.add_scalar(f"seed{r['seed']}/{k}", v, int(r["env_steps"]))

    def log_video(self, tag: str, frames: Any, step: int, fps: float) -> None:
        """Add a clip (uint8 [T, H, W, 3]) to TensorBoard at ``step`` as an animated GIF image summary.

        TensorBoard's image dashboard plays animated GIFs. tensorboardX's own ``add_video``
        encodes them with moviepy, which mjxrl does not depend on, so the GIF is encoded here
        with imageio and written as the same image summary.
        """
        if self._tb is None:
            return
        import imageio.v3 as iio
        import numpy as np
        from tensorboardX.proto.summary_pb2 import Summary

        clip, duration_ms = _gif_frames(np.asarray(frames), fps)
        gif = iio.imwrite("<bytes>", clip, extension=".gif", duration=duration_ms, loop=0)
        _, h, w, c = clip.shape
        image = Summary.Image(height=h, width=w, colorspace=c, encoded_image_string=gif)
        self._tb._get_file_writer().add_summary(Summary(value=[Summary.Value(tag=tag, image=image)]), step)
        self._tb.flush()

    def close(self) -> None:
        """Flush and close the TensorBoard writer."""
        if self._tb is not None:
            self._tb.close()


GIF_MAX_FPS = 25.0


def _gif_frames(frames, fps: float, max_fps: float = GIF_MAX_FPS):
    """``(frames subsampled, each frame's duration in ms)`` for a GIF that plays at ``fps``, at
    most ``max_fps`` frames a second: GIF delays are whole centiseconds, browsers play delays
    of 10 ms or less at 100 ms, and fewer frames keep the event file small."""
    stride = max(1, math.ceil(fps / max_fps))
    return frames[::stride], 1000.0 * stride / fps


def plot_curve(csv_path: pathlib.Path, png_path: pathlib.Path, title: str = "") -> None:
    """Plot episode return (and eval return) against env steps, one line per seed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with pathlib.Path(csv_path).open() as f:
        rows = list(csv.DictReader(f))
    fig, ax = plt.subplots(figsize=(6, 4))
    eval_key = next((k for k in (rows[0] if rows else {}) if k.startswith("eval_") and not k.endswith("_std")), None)
    for seed in sorted({r["seed"] for r in rows}):
        mine = [r for r in rows if r["seed"] == seed]
        pts = [(float(r["env_steps"]), float(r["episode_return"])) for r in mine
               if r.get("episode_return") not in (None, "", "nan")]
        if pts:
            ax.plot(*zip(*pts), label=f"seed {seed}")
        ev = [(float(r["env_steps"]), float(r[eval_key])) for r in mine
              if eval_key and r.get(eval_key) not in (None, "", "nan")]
        if ev:
            ax.plot(*zip(*ev), "o--", label=f"{eval_key} seed {seed}")
    ax.set_xlabel("env steps")
    ax.set_ylabel("episode return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if ax.lines:
        ax.legend()
    fig.tight_layout()
    try:
        files.write_atomic(png_path, lambda f: fig.savefig(f, format="png", dpi=100), binary=True)
    finally:
        plt.close(fig)
