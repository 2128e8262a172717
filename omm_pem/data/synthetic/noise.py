"""Imperfections of real capture: hand tremor, marker noise, and occlusion gaps filled in time."""

from __future__ import annotations

import numpy as np

__all__ = ["tremor", "add_noise", "add_dropout"]


def tremor(rng: np.random.Generator, times: np.ndarray, slow: bool = False) -> np.ndarray:
    """A smooth random signal of unit scale: three sinusoids per channel, (T, 3).

    ``slow`` uses 0.05–0.3 Hz (postural wander) instead of 0.3–2.5 Hz (tremor and drift).
    """
    lo, hi = (0.05, 0.3) if slow else (0.3, 2.5)
    freq = rng.uniform(lo, hi, (3, 3))
    phase = rng.uniform(0.0, 2 * np.pi, (3, 3))
    waves = np.sin(2 * np.pi * freq[None] * times[:, None, None] + phase[None])  # (T, 3 waves, 3)
    return waves.sum(1) / np.sqrt(1.5)


def add_noise(rng: np.random.Generator, human: np.ndarray, objects: np.ndarray, held: np.ndarray,
              sigma: float, still_objects: bool) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Gaussian marker noise of ``sigma`` mm on the body, and on objects where ``held`` (T, N).

    Objects keep their exact values at frames where nobody holds them, unless ``still_objects``.
    """
    if sigma <= 0:
        return human, objects
    human = human + rng.normal(0.0, sigma, human.shape)
    noise = rng.normal(0.0, sigma, objects.shape)
    if not still_objects:
        noise *= held[:, :, None, None]
    return human, objects + noise


def add_dropout(rng: np.random.Generator, human: np.ndarray, rate: float, gap: tuple[int, int]) -> np.ndarray:
    """Drop about ``rate`` of each marker's frames in gaps and fill them by linear interpolation.

    Shape:
        human (T, J, 3) -> (T, J, 3), finite.
    """
    if rate <= 0:
        return human
    T, J, _ = human.shape
    lo, hi = gap
    mean = 0.5 * (lo + hi)
    counts = rng.poisson(rate * T / mean, J)
    out = human.copy()
    frames = np.arange(T)
    for j in np.flatnonzero(counts):
        starts = rng.integers(0, T, counts[j])
        lengths = rng.integers(lo, hi + 1, counts[j])
        lost = np.zeros(T, dtype=bool)
        for s, n in zip(starts, lengths, strict=True):
            lost[s : s + n] = True
        keep = ~lost
        if keep.sum() < 2:
            continue
        for c in range(3):
            out[lost, j, c] = np.interp(frames[lost], frames[keep], human[keep, j, c])
    return out
