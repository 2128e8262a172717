"""``LoadResult``: what a dataset loader returns, the recordings it read and the files it skipped.

Every loader of a real dataset (KIT MoCap, KIT RGBD) returns one. With ``on_error="raise"`` the
``skipped`` list is always empty, because the first bad file raises; with ``on_error="skip"`` each
bad file is listed once, with the reason, so that a partial dataset is never silent.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

from .sequence import Sequence

__all__ = ["LoadResult"]


@dataclass
class LoadResult:
    """Recordings loaded from a dataset, and the files that were skipped.

    Attributes:
        sequences (list[Sequence]): the recordings that loaded, in a stable (sorted) order.
        skipped (list[tuple[str, str]]): ``(path, reason)`` for each file skipped because it was
            bad; the path names the offending file, the reason says what was wrong with it.

    Example:
        >>> result = LoadResult(sequences=[], skipped=[("a/take_0.json", "truncated JSON")])
        >>> len(result), result.summary().splitlines()[0]
        (0, 'loaded 0 recordings, skipped 1 file')
    """

    sequences: list[Sequence] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)

    def __iter__(self) -> Iterator[Sequence]:
        return iter(self.sequences)

    def __len__(self) -> int:
        return len(self.sequences)

    def summary(self) -> str:
        """A human-readable account: how many recordings loaded, and each skipped file with why."""
        n, k = len(self.sequences), len(self.skipped)
        lines = [
            f"loaded {n} recording{'' if n == 1 else 's'}, skipped {k} file{'' if k == 1 else 's'}"
        ]
        lines.extend(f"  skipped {path}: {reason}" for path, reason in self.skipped)
        return "\n".join(lines)
