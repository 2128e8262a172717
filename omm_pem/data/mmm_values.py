"""Bulk conversion of MMM value texts into arrays: one numpy call per sensor, not a float per value.

The parser (:mod:`omm_pem.data.mmm`) collects, per ``Sensor``, the ``timestep`` attributes and the
texts of the value elements (``RootPosition``, ``JointPosition``, ``MarkerPosition``, ...). The
functions here turn those lists into arrays. When a text is wrong they raise
:class:`ValueTextError` with its index, so that the parser can name the element and its line.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ValueTextError", "read_times", "read_rows", "read_markers", "check_finite"]


class ValueTextError(ValueError):
    """A value text is wrong.

    Attributes:
        index (int): position of the text in the list given.
        of (str): what the list holds, ``"measurement"`` (one text per Measurement) or
            ``"marker"`` (one per MarkerPosition).
    """

    def __init__(self, message: str, index: int, of: str = "measurement") -> None:
        super().__init__(message)
        self.index, self.of = index, of


def read_times(stamps: list[str | None]) -> np.ndarray:
    """``Measurement@timestep`` strings as (T,) seconds; finite and strictly increasing."""
    try:
        times = np.array(stamps, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        times = np.array([_float_or_nan(s) for s in stamps], dtype=np.float64)
    bad = ~np.isfinite(times)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueTextError(f"Measurement #{i + 1} has timestep={stamps[i]!r}; expected seconds "
                             "as a finite number", i)
    steps = np.diff(times)
    if np.any(steps <= 0):
        i = int(np.flatnonzero(steps <= 0)[0]) + 1
        raise ValueTextError(f"timesteps must increase strictly; measurement #{i + 1} has "
                             f"{stamps[i]} after {stamps[i - 1]}", i)
    return times


def _float_or_nan(text: str | None) -> float:
    try:
        return float(text)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return float("nan")


def read_rows(texts: list[str | None], width: int, what: str, of: str = "measurement") -> np.ndarray:
    """Texts of ``width`` whitespace-separated numbers each, as (len(texts), width) float64.

    One ``numpy.loadtxt`` over all the texts at once, a line each (it checks the count per text
    too); the per-text loop runs only when that fails: to find the offending text, or to read
    texts whose numbers are spread over several lines.

    Raises:
        ValueTextError: for a missing text, a wrong count or a token that is not a number.
    """
    if not texts:
        return np.zeros((0, width))
    if None not in texts:
        try:
            rows = np.loadtxt(texts, dtype=np.float64, comments=None, ndmin=2)
            if rows.shape == (len(texts), width):
                return rows
        except ValueError:
            pass  # a text with a wrong count or token, or a line break inside one: below
    for i, text in enumerate(texts):
        if text is None:
            raise ValueTextError(f"missing <{what}>", i, of)
        tokens = text.split()
        if len(tokens) != width:
            shown = text.strip() if len(text.strip()) < 80 else text.strip()[:77] + "..."
            raise ValueTextError(f"<{what}> holds {len(tokens)} numbers, expected {width}: "
                                 f"{shown!r}", i, of)
        try:
            [float(t) for t in tokens]
        except ValueError:
            raise ValueTextError(f"<{what}> is not numeric: {text.strip()!r}", i, of) from None
    # every text is well formed, but one spans lines (XML allows any whitespace between numbers)
    return np.array([text.split() for text in texts], dtype=np.float64).reshape(len(texts), width)


def check_finite(values: np.ndarray, what: str, of: str = "measurement") -> None:
    """Raise for the first row of ``values`` (n, ...) holding NaN or inf."""
    bad = ~np.isfinite(values.reshape(len(values), -1)).all(1)
    if bad.any():
        raise ValueTextError(f"<{what}> holds NaN or infinite values", int(np.argmax(bad)), of)


def read_markers(names_flat: list[str | None], offsets: list[int],
                 texts: list[str | None]) -> tuple[tuple[str, ...], np.ndarray]:
    """MarkerPosition values as (T, M, 3) over the M names seen, NaN where one is absent.

    Args:
        names_flat: ``MarkerPosition@name`` of every marker element, in document order.
        offsets: per measurement, the index of its first marker element (T entries).
        texts: the text of every marker element.

    Returns:
        The marker names (the first measurement's order, then any new ones as first seen) and
        the values. NaN in a text stays NaN (a dropped sample); inf is an error.
    """
    T = len(offsets)
    if None in names_flat:
        raise ValueTextError("a MarkerPosition has no name attribute", names_flat.index(None),
                             "marker")
    rows = read_rows(texts, 3, "MarkerPosition", "marker")
    if np.isinf(rows).any():
        raise ValueTextError("infinite MarkerPosition value",
                             int(np.argwhere(np.isinf(rows))[0, 0]), "marker")
    counts = np.diff(np.r_[offsets, len(names_flat)]).astype(np.int64)
    M = int(counts[0]) if T else 0
    first = names_flat[:M]
    if T and (counts == M).all() and names_flat == first * T and len(set(first)) == M:
        return tuple(first), rows.reshape(T, M, 3)  # every measurement alike: the usual case
    names = tuple(dict.fromkeys(names_flat))
    index = {n: k for k, n in enumerate(names)}
    col = np.fromiter((index[n] for n in names_flat), dtype=np.int64, count=len(names_flat))
    frame = np.repeat(np.arange(T), counts)
    cell = frame * max(len(names), 1) + col
    _, first_seen, seen = np.unique(cell, return_index=True, return_counts=True)
    if (seen > 1).any():
        k = int(np.setdiff1d(np.arange(cell.size), first_seen)[0])
        raise ValueTextError(f"marker {names_flat[k]!r} appears twice in one measurement", k,
                             "marker")
    values = np.full((T, len(names), 3), np.nan)
    values[frame, col] = rows
    return names, values
