"""Rigid motions for the synthetic generator: rotations, poses, and smooth interpolation in time.

Everything is plain numpy, vectorised over a leading time axis, so that a recording is built from a
few dozen array operations rather than a loop over its frames. Rotations are 3 × 3 matrices acting
on column vectors; a :class:`Pose` maps local points ``q`` to ``R q + p``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "Pose",
    "unit",
    "rotation_about",
    "rot_x",
    "rot_z",
    "exp_map",
    "log_map",
    "smoothstep",
    "ramped_phase",
]

_EPS = 1e-9


def unit(v: np.ndarray) -> np.ndarray:
    """``v`` divided by its norm along the last axis (zero vectors stay zero)."""
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, _EPS)


def exp_map(rotvec: np.ndarray) -> np.ndarray:
    """Rotation matrices from rotation vectors (Rodrigues' formula).

    Shape:
        rotvec (..., 3) -> (..., 3, 3).
    """
    rotvec = np.asarray(rotvec, dtype=np.float64)
    theta = np.linalg.norm(rotvec, axis=-1)
    x, y, z = np.moveaxis(rotvec / np.maximum(theta, _EPS)[..., None], -1, 0)
    c, s = np.cos(theta), np.sin(theta)
    C = 1.0 - c
    R = np.empty(rotvec.shape + (3,))
    R[..., 0, 0], R[..., 0, 1], R[..., 0, 2] = c + x * x * C, x * y * C - z * s, x * z * C + y * s
    R[..., 1, 0], R[..., 1, 1], R[..., 1, 2] = y * x * C + z * s, c + y * y * C, y * z * C - x * s
    R[..., 2, 0], R[..., 2, 1], R[..., 2, 2] = z * x * C - y * s, z * y * C + x * s, c + z * z * C
    return R


def log_map(R: np.ndarray) -> np.ndarray:
    """Rotation vectors of rotation matrices, robust near 0 and π.

    Shape:
        R (..., 3, 3) -> (..., 3).
    """
    R = np.asarray(R, dtype=np.float64)
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos)
    axis = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sin = np.sin(theta)
    small = sin > 1e-6
    scale = np.where(small, theta / np.where(small, 2.0 * sin, 1.0), 0.5)
    rv = axis * scale[..., None]
    # Near π the skew part vanishes: take the axis from the symmetric part instead.
    near_pi = (~small) & (cos < 0)
    if np.any(near_pi):
        B = (R[near_pi] + np.eye(3)) / 2.0
        col = np.argmax(np.diagonal(B, axis1=-2, axis2=-1), axis=-1)
        ax = unit(B[np.arange(len(col)), :, col])
        rv[near_pi] = ax * theta[near_pi][..., None]
    return rv


def rotation_about(axis: np.ndarray, angle: np.ndarray | float) -> np.ndarray:
    """Rotation by ``angle`` (rad) about unit ``axis``; broadcasts, (..., 3) × (...) -> (..., 3, 3)."""
    return exp_map(unit(np.asarray(axis, dtype=np.float64)) * np.asarray(angle)[..., None])


def rot_x(angle: np.ndarray | float) -> np.ndarray:
    """Rotation about the x axis, (...) -> (..., 3, 3)."""
    return rotation_about(np.array([1.0, 0.0, 0.0]), angle)


def rot_z(angle: np.ndarray | float) -> np.ndarray:
    """Rotation about the z axis, (...) -> (..., 3, 3)."""
    return rotation_about(np.array([0.0, 0.0, 1.0]), angle)


def smoothstep(s: np.ndarray) -> np.ndarray:
    """Minimum-jerk blend 10s³ − 15s⁴ + 6s⁵ of ``s`` clipped to [0, 1]: zero speed at both ends."""
    s = np.clip(s, 0.0, 1.0)
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


def ramped_phase(t: np.ndarray, duration: float, period: float, ramp: float) -> np.ndarray:
    """Phase (rad) of a periodic motion whose rate ramps up from 0 and back down to 0.

    The rate is 2π / ``period`` between the ramps and grows linearly over the first and last
    ``ramp`` seconds, so the motion starts and stops at rest. ``t`` is time since the start.
    """
    t = np.clip(np.asarray(t, dtype=np.float64), 0.0, duration)
    r = min(ramp, duration / 2.0)
    e = np.where(t < r, t * t / (2.0 * r), t - r / 2.0)
    tail = duration - t
    e = np.where(tail < r, duration - r - tail * tail / (2.0 * r), e)
    return 2.0 * np.pi * e / period


@dataclass(frozen=True)
class Pose:
    """Rigid transforms ``q -> R q + p``, one or many.

    Attributes:
        R (np.ndarray): (..., 3, 3) rotations.
        p (np.ndarray): (..., 3) translations, mm.
    """

    R: np.ndarray
    p: np.ndarray

    @classmethod
    def identity(cls, n: int | None = None) -> Pose:
        """The identity, single or repeated ``n`` times."""
        if n is None:
            return cls(np.eye(3), np.zeros(3))
        return cls(np.broadcast_to(np.eye(3), (n, 3, 3)).copy(), np.zeros((n, 3)))

    def __matmul__(self, other: Pose) -> Pose:
        return Pose(self.R @ other.R, (self.R @ other.p[..., None])[..., 0] + self.p)

    def inv(self) -> Pose:
        """The inverse transform."""
        Rt = np.swapaxes(self.R, -1, -2)
        return Pose(Rt, -(Rt @ self.p[..., None])[..., 0])

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform local points: R (..., 3, 3), points (..., K, 3) -> (..., K, 3)."""
        return np.einsum("...ij,...kj->...ki", self.R, points) + self.p[..., None, :]

    def __getitem__(self, index) -> Pose:
        return Pose(self.R[index], self.p[index])

    def __len__(self) -> int:
        return self.p.shape[0]

    def repeat(self, n: int) -> Pose:
        """A single pose repeated ``n`` times."""
        return Pose(np.broadcast_to(self.R, (n, 3, 3)).copy(), np.broadcast_to(self.p, (n, 3)).copy())

    def interpolate(self, other: Pose, s: np.ndarray) -> Pose:
        """Geodesic blend from this single pose to ``other`` at fractions ``s`` (n,)."""
        rv = log_map(self.R.T @ other.R)
        R = self.R @ exp_map(s[:, None] * rv)
        p = self.p + s[:, None] * (other.p - self.p)
        return Pose(R, p)
