"""Training records: ``metrics.csv`` rewritten atomically, TensorBoard when it is installed, and bars.

The CSV holds one row per epoch (epoch, step, every training loss term, the validation terms on
the epochs that validate, the learning rate, the wall time). It is rewritten whole from the run's
history after every epoch, so after a resume it holds exactly the history of the checkpoint.
"""

from __future__ import annotations

import csv
import io
import logging
import os
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ._atomic import atomic_write

__all__ = ["write_metrics_csv", "read_metrics_csv", "RunLogger"]

logger = logging.getLogger("omm_pem.train")


def write_metrics_csv(history: list[Mapping[str, Any]], path: str | os.PathLike) -> Path:
    """Write ``history`` (one dict per epoch) as CSV, via a temporary file and ``os.replace``."""
    path = Path(path)
    columns: list[str] = []
    for row in history:
        columns += [k for k in row if k not in columns]
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    for row in history:
        writer.writerow({k: ("" if row.get(k) is None else row[k]) for k in columns})
    return atomic_write(path, lambda handle: handle.write(text.getvalue()))


def read_metrics_csv(path: str | os.PathLike) -> list[dict[str, str]]:
    """The rows of a ``metrics.csv`` as dicts of strings."""
    with open(path, encoding="utf-8", newline="") as handle:
        return list(csv.DictReader(handle))


def _short(name: str) -> str:
    """``reconstruction/human`` -> ``r/human`` for the progress bar."""
    stage, _, term = name.rpartition("/")
    return f"{stage[:1]}/{term}" if stage else term


class RunLogger:
    """Progress bars, TensorBoard scalars and epoch summaries of rank 0 (silent elsewhere).

    Args:
        out_dir (Path): run folder; TensorBoard writes under ``out_dir/tensorboard``.
        enabled (bool): this process logs (rank 0).
        progress (bool): show tqdm bars (only when stderr is a terminal).
    """

    def __init__(self, out_dir: Path, enabled: bool, progress: bool) -> None:
        self.enabled = enabled
        self.bars = enabled and progress and sys.stderr.isatty()
        self.writer = None
        if enabled:
            try:
                from torch.utils.tensorboard import SummaryWriter  # optional: needs tensorboard
            except ImportError:
                logger.debug("tensorboard is not installed; logging to metrics.csv only")
            else:
                self.writer = SummaryWriter(str(out_dir / "tensorboard"))

    def bar(self, total: int, epoch: int, epochs: int):
        """A tqdm bar over the batches of one epoch (disabled when bars are off)."""
        from tqdm.auto import tqdm

        return tqdm(total=total, desc=f"epoch {epoch + 1}/{epochs}", unit="batch", leave=False,
                    disable=not self.bars, dynamic_ncols=True)  # fmt: skip

    def step(self, bar, step: int, running: Mapping[str, float]) -> None:
        """Show the running means on the bar and log them to TensorBoard."""
        if not self.enabled:
            return
        bar.set_postfix({_short(k): f"{v:.4g}" for k, v in running.items()}, refresh=False)
        if self.writer is not None:
            for key, value in running.items():
                self.writer.add_scalar(f"step/{key}", value, step)

    def epoch(self, row: Mapping[str, Any], epochs: int) -> None:
        """One summary line per epoch, and the epoch's scalars."""
        if not self.enabled:
            return
        val = row.get("val/total")
        text = f"epoch {row['epoch']}/{epochs} step {row['step']}: train {row['train/total']:.5g}"
        text += "" if val is None else f", val {val:.5g}"
        if self.bars:
            from tqdm.auto import tqdm

            tqdm.write(text, file=sys.stderr)
        logger.info(text)
        if self.writer is not None:
            for key, value in row.items():
                if isinstance(value, float) and key not in ("epoch", "step"):
                    self.writer.add_scalar(f"epoch/{key}", value, int(row["epoch"]))
            self.writer.flush()

    def close(self) -> None:
        """Flush and close TensorBoard."""
        if self.writer is not None:
            self.writer.close()
