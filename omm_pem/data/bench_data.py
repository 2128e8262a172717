"""Throughput of the window pipeline, for ``omm-pem bench``.

What one data-loader worker does per batch: extract windows (slicing, distractors, masking,
padding) and collate them into a :class:`~omm_pem.data.batch.Batch`. Building the dataset
(resampling, BPS, donor lists) happens once and is not timed.
"""

from __future__ import annotations

import time
from collections.abc import Iterable

from .dataset import WindowDataset, collate_windows
from .sequence import Sequence
from .windows import WindowConfig

__all__ = ["benchmark_windowing"]


def benchmark_windowing(
    sequences: Iterable[Sequence] | WindowDataset,
    config: WindowConfig | None = None,
    n: int = 2000,
    batch_size: int = 32,
    train: bool = True,
    seed: int = 0,
    repeats: int = 3,
) -> float:
    """Windows per second extracted and collated, the best of ``repeats`` runs of ``n`` windows.

    Args:
        sequences (Iterable[Sequence] | WindowDataset): recordings, or a dataset built already.
        config (WindowConfig | None): used when building the dataset; BPS is off unless the
            config asks for it (it only costs construction time).
        n (int): windows per run; the dataset is cycled when it has fewer.
        batch_size (int): windows per collated batch.
        train (bool), seed (int): as for :class:`WindowDataset`.
        repeats (int): runs; the fastest is reported, as timing noise only ever slows a run down.

    Returns:
        float: windows per second.

    Example:
        >>> benchmark_windowing(sequences, WindowConfig(bps_points=0), n=500)  # doctest: +SKIP
    """
    if n < 1 or batch_size < 1 or repeats < 1:
        raise ValueError(
            f"n, batch_size, repeats: expected positive integers, got {n}, {batch_size}, {repeats}"
        )
    if isinstance(sequences, WindowDataset):
        dataset = sequences
    else:
        dataset = WindowDataset(sequences, config or WindowConfig(bps_points=0), train, seed)
    size = len(dataset)
    collate_windows([dataset[i % size] for i in range(min(batch_size, n))])  # warm-up
    best = float("inf")
    for _ in range(repeats):
        begin = time.perf_counter()
        for first in range(0, n, batch_size):
            collate_windows([dataset[i % size] for i in range(first, min(first + batch_size, n))])
        best = min(best, time.perf_counter() - begin)
    return n / best
