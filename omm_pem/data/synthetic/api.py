"""Datasets of synthetic recordings and the generation benchmark."""

from __future__ import annotations

import time
from collections.abc import Sequence as Seq

import numpy as np

from ..sequence import Sequence
from .config import SyntheticConfig
from .generator import generate_sequence
from .tasks import TASKS

__all__ = ["generate_dataset", "benchmark_generation", "take_seed"]


def take_seed(seed: int, task: str, subject: int, take: int) -> int:
    """The per-recording seed of a dataset: a hash of (dataset seed, task, subject, take)."""
    ss = np.random.SeedSequence([int(seed), TASKS.index(task), int(subject), int(take)])
    return int(ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


def generate_dataset(tasks: Seq[str] = TASKS, subjects: int = 4, takes: int = 3, seed: int = 0,
                     config: SyntheticConfig | None = None) -> list[Sequence]:  # fmt: skip
    """Every (task, subject, take) recording, in that order.

    Takes are numbered from 0 as in KIT, so the KIT split (takes 0–1 train, take 2 validation)
    applies unchanged. Subjects keep their bodies across tasks and takes.

    Args:
        tasks (Sequence[str]): task names from :data:`TASKS`.
        subjects (int): number of subjects (0 … subjects − 1).
        takes (int): takes per task and subject.
        seed (int): dataset seed; each recording's seed is derived from it by :func:`take_seed`.
        config (SyntheticConfig | None): generator settings.
    """
    if isinstance(tasks, str):
        raise ValueError(f"tasks: expected a sequence of task names, got the string {tasks!r}")
    unknown = [t for t in tasks if t not in TASKS]
    if unknown:
        raise ValueError(f"tasks: unknown synthetic tasks {unknown}; expected names from {TASKS}")
    if subjects < 1 or takes < 1:
        raise ValueError(f"subjects/takes: expected >= 1 each, got {subjects}/{takes}")
    return [
        generate_sequence(task, take_seed(seed, task, s, k), config, subject=s, take=k)
        for task in tasks
        for s in range(subjects)
        for k in range(takes)
    ]


def benchmark_generation(n: int = 20, config: SyntheticConfig | None = None) -> float:
    """Recordings generated per second on this process (one core), over ``n`` recordings that
    cycle through the tasks; mesh construction is warmed up first and not counted."""
    if n < 1:
        raise ValueError(f"n: expected >= 1, got {n}")
    for task in TASKS:
        generate_sequence(task, 0, config)
    start = time.perf_counter()
    for i in range(n):
        generate_sequence(TASKS[i % len(TASKS)], 1000 + i, config)
    return n / (time.perf_counter() - start)
