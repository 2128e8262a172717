"""Resampling a recording onto a uniform time grid (``data_formats.md`` A.10.2).

The authors resample every KIT MoCap stream to 10 Hz: each query time t0 + k / rate is linearly
interpolated between the two raw samples that bracket it, and query times outside the recording take
the end value. Discrete streams (per-hand contact and actions) are not interpolated: a frame takes
the value of the annotation segment that contains its time, i.e. of the latest raw sample at or
before it (A.10.1, A.7: start <= t < end).
"""

from __future__ import annotations

import numpy as np

from .sequence import Sequence

__all__ = ["resample", "resample_times", "interpolate"]

#: Slack, in seconds, when deciding whether the last grid time still lies inside the recording;
#: it absorbs the rounding of time stamps written with a few decimals.
_TIME_EPS = 1e-6


def resample_times(times: np.ndarray, rate: float = 10.0) -> np.ndarray:
    """The uniform grid t0 + k / rate, k = 0, 1, ..., that stays inside ``[times[0], times[-1]]``.

    Args:
        times (np.ndarray): raw, strictly increasing time stamps in seconds, (T,).
        rate (float): output frames per second.

    Returns:
        np.ndarray: (T',) float64; ``k / rate`` is computed by division so that grid times are the
        correctly rounded decimals (0.3, not 0.30000000000000004).
    """
    if not rate > 0:
        raise ValueError(f"rate: expected a positive number of frames per second, got {rate!r}")
    times = np.asarray(times, dtype=np.float64)
    span = float(times[-1] - times[0])
    count = int(np.floor(span * rate + _TIME_EPS)) + 1
    return times[0] + np.arange(count, dtype=np.float64) / rate


def _brackets(times: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raw samples i, i + 1 around each query and the weight w of sample i + 1, in [0, 1]."""
    right = np.searchsorted(times, query, side="right").clip(1, len(times) - 1)
    left = right - 1
    weight = ((query - times[left]) / (times[right] - times[left])).clip(0.0, 1.0)
    return left, right, weight


def interpolate(times: np.ndarray, values: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Linear interpolation of all channels of ``values`` at once, with clamped ends.

    One ``searchsorted`` serves every channel: the result at a query q between raw samples i and
    i + 1 is ``v[i] + w (v[i+1] - v[i])`` with ``w = (q - t[i]) / (t[i+1] - t[i])``. This form
    returns ``v[i]`` bit for bit where w = 0 and where the stream is constant, so a still object
    stays exactly still after resampling.

    Args:
        times (np.ndarray): strictly increasing sample times, (T,).
        values (np.ndarray): samples, (T, ...) any trailing shape.
        query (np.ndarray): query times, (Q,).

    Returns:
        np.ndarray: (Q, ...) float64.
    """
    values = np.asarray(values, dtype=np.float64)
    if values.shape[0] == 1:
        return np.repeat(values, len(query), axis=0)
    left, right, weight = _brackets(times, query)
    weight = weight.reshape((-1,) + (1,) * (values.ndim - 1))
    lo, hi = values[left], values[right]
    return lo + weight * (hi - lo)


def _with_confidence(
    times: np.ndarray, human: np.ndarray, confidence: np.ndarray, query: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Interpolate detected joints; a frame that draws on an undetected sample stays undetected.

    An undetected joint has confidence 0 and position 0 (``Sequence``), so blending it would
    invent a position: such frames keep confidence 0 and position 0.
    """
    pose, conf = interpolate(times, human, query), interpolate(times, confidence, query)
    if len(times) > 1:
        left, right, weight = _brackets(times, query)
        w = weight[:, None]
        missing = ((confidence[left] == 0) & (w < 1)) | ((confidence[right] == 0) & (w > 0))
        conf[missing] = 0.0
        pose[missing] = 0.0
    return pose, conf


def _previous_sample(times: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Index of the latest raw sample at or before each query time (the first before the start)."""
    return (np.searchsorted(times, query + _TIME_EPS, side="right") - 1).clip(0, len(times) - 1)


def resample(sequence: Sequence, rate: float = 10.0) -> Sequence:
    """Resample every stream of a recording at ``rate`` frames per second (A.10.2).

    Continuous streams (human, fingers, objects, table, human confidence) are linearly
    interpolated at t0 + k / rate; contact and actions take the value of the segment containing
    each time. A joint is interpolated only between detected samples (confidence > 0), otherwise
    it stays undetected (0). A recording already on that grid is returned as it is.

    Args:
        sequence (Sequence): a recording at any (possibly irregular) sampling.
        rate (float): output frames per second; 10 as in the paper.

    Returns:
        Sequence: the resampled recording; ``meta["rate"]`` records ``rate``.

    Shape:
        human (T, J, D) -> (T', J, D) with T' = floor((t_last - t0) * rate) + 1; likewise objects
        (T, N, K, D), fingers (T, 2, F), table (T, D), contact (T, 2), actions (T, 2).

    Example:
        >>> from omm_pem.data.resample import resample_times
        >>> resample_times(np.array([0.0, 0.25, 0.5]), rate=10.0).tolist()
        [0.0, 0.1, 0.2, 0.3, 0.4, 0.5]
    """
    query = resample_times(sequence.times, rate)
    meta = {**sequence.meta, "rate": float(rate)}
    if len(query) == sequence.num_frames and np.allclose(query, sequence.times, rtol=0, atol=1e-9):
        return sequence.replace(meta=meta) if sequence.meta.get("rate") != rate else sequence
    times = sequence.times
    nearest = _previous_sample(times, query)

    def lerp(values: np.ndarray | None) -> np.ndarray | None:
        return None if values is None else interpolate(times, values, query)

    confidence = sequence.human_confidence
    if confidence is None:
        human = lerp(sequence.human)
    else:
        human, confidence = _with_confidence(times, sequence.human, confidence, query)
    return sequence.replace(
        times=query,
        human=human,
        objects=lerp(sequence.objects),
        fingers=lerp(sequence.fingers),
        table=lerp(sequence.table),
        contact=sequence.contact[nearest],
        actions=None if sequence.actions is None else sequence.actions[nearest],
        human_confidence=confidence,
        meta=meta,
    )
