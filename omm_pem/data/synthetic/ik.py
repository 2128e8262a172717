"""Arms by analytic inverse kinematics, hand frames, the 9 arm markers, and finger angles.

Each arm is a two-link chain (upper arm ≈ 0.186 H, forearm ≈ 0.146 H, ``data_formats.md`` A.12)
from the shoulder joint centre to the wrist. For a wrist target at distance d the elbow lies on a
circle about the shoulder–wrist line; the *swivel* picks the point of that circle, measured from
the direction that points the elbow down, back and outward as in relaxed reaching. Targets beyond
93 % of the arm's length are pulled in smoothly (``tanh``) so the chain never locks straight.

A hand frame has columns (x: towards the fingers, y, z: out of the palm); the thumb lies along
−σ y, σ = −1 for the left hand and +1 for the right, so both hands share one right-handed frame
convention while their markers mirror.
"""

from __future__ import annotations

import numpy as np

from .geometry import unit

__all__ = [
    "ARM_MARKERS",
    "solve_arm",
    "arm_markers",
    "hand_frame",
    "hand_frame_from_fingers",
    "grip_offsets",
    "finger_angles",
]

#: Arm markers in the order of ``Skeleton.kit_mmm().arm_joints`` (without the side prefix).
ARM_MARKERS: tuple[str, ...] = ("UPA", "AEL", "AOL", "FRA", "HPS", "HTS", "IFD", "WPS", "WTS")

# Hand markers in the hand frame as fractions of the hand length: (fingers, thumb side, palm).
_HAND_LOCAL = {
    "HPS": (0.37, -0.20, -0.11), "HTS": (0.32, 0.19, -0.11), "IFD": (0.57, 0.11, -0.09),
    "WPS": (0.00, -0.20, -0.04), "WTS": (0.00, 0.22, -0.04),
}  # fmt: skip
_REACH_KNEE = 0.93  # fraction of the arm length up to which the wrist reaches its target exactly
_REACH_MAX = 0.985

# Finger angles (rad) in KIT_FINGER_JOINTS order: open hand and a full power grip.
_OPEN = np.array([0.30, 0.15, 0.10, 0.20, 0.15, 0.20, 0.10, 0.05, 0.15, 0.20, 0.10, 0.15, 0.20,
                  0.10, -0.05, 0.15, 0.20, 0.10, -0.10])  # fmt: skip
_CLOSED = np.array([0.90, 0.50, 0.40, 0.60, 1.20, 1.40, 0.80, 0.00, 1.25, 1.45, 0.85, 1.30, 1.50,
                    0.85, 0.00, 1.35, 1.50, 0.90, -0.05])  # fmt: skip


def hand_frame(palm: np.ndarray, thumb: np.ndarray, side: int) -> np.ndarray:
    """Hand rotation from the palm normal and the rough thumb direction.

    Args:
        palm (np.ndarray): direction out of the palm (towards the held object), (..., 3).
        thumb (np.ndarray): where the thumb should point; made orthogonal to ``palm``, (..., 3).
        side (int): 0 left, 1 right.

    Shape:
        (..., 3, 3), columns (x, y, z).
    """
    sigma = 2.0 * side - 1.0
    z = unit(palm)
    t = unit(thumb - np.sum(thumb * z, -1, keepdims=True) * z)
    y = -sigma * t
    return np.stack([np.cross(y, z), y, z], axis=-1)


def hand_frame_from_fingers(palm: np.ndarray, fingers: np.ndarray) -> np.ndarray:
    """Hand rotation from the palm normal and the rough finger direction, (..., 3, 3)."""
    z = unit(palm)
    x = unit(fingers - np.sum(fingers * z, -1, keepdims=True) * z)
    return np.stack([x, np.cross(z, x), z], axis=-1)


def grip_offsets(hand_length: float) -> tuple[float, float]:
    """Wrist-to-grip distances (along the fingers, along the palm normal) for a hand, mm."""
    return 0.42 * hand_length, 0.13 * hand_length


def solve_arm(
    shoulder: np.ndarray,
    target: np.ndarray,
    upper: float,
    fore: float,
    elbow_hint: np.ndarray,
    swivel: np.ndarray,
    side: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Two-link analytic IK with an elbow swivel.

    Args:
        shoulder (np.ndarray): shoulder joint centres, (T, 3) mm.
        target (np.ndarray): wrist targets, (T, 3) mm.
        upper (float): upper-arm length L1, mm.
        fore (float): forearm length L2, mm.
        elbow_hint (np.ndarray): direction the elbow points at zero swivel, (T, 3) or (3,).
        swivel (np.ndarray): rotation of the elbow about the shoulder–wrist line, (T,) rad;
            positive lifts the elbow outwards on either side.
        side (int): 0 left, 1 right.

    Returns:
        ``(elbow, wrist, bend, axis)``, each (T, 3): the elbow and the reached wrist (equal to the
        target unless it lies beyond 93 % of the reach), the unit direction from the
        shoulder–wrist line to the elbow, and the unit shoulder-to-wrist direction. By
        construction ``|elbow − shoulder| = L1`` and ``|wrist − elbow| = L2``.
    """
    sigma = 2.0 * side - 1.0
    v = target - shoulder
    d = np.linalg.norm(v, axis=-1)
    axis = v / np.maximum(d, 1e-9)[:, None]
    length = upper + fore
    knee, top = _REACH_KNEE * length, _REACH_MAX * length
    d = np.where(d > knee, knee + (top - knee) * np.tanh((d - knee) / (top - knee)), d)
    d = np.maximum(d, 1.05 * abs(upper - fore) + 1.0)
    a = (upper**2 - fore**2 + d**2) / (2.0 * d)
    r = np.sqrt(np.maximum(upper**2 - a**2, 0.0))
    hint = np.broadcast_to(elbow_hint, v.shape)
    ref = hint - np.sum(hint * axis, -1, keepdims=True) * axis
    fallback = np.cross(axis, np.array([sigma, 0.0, 0.0]))
    ref = np.where(np.linalg.norm(ref, axis=-1, keepdims=True) < 1e-3, fallback, ref)
    n1 = unit(ref)
    n2 = -sigma * np.cross(axis, n1)
    bend = np.cos(swivel)[:, None] * n1 + np.sin(swivel)[:, None] * n2
    elbow = shoulder + a[:, None] * axis + r[:, None] * bend
    wrist = shoulder + d[:, None] * axis
    return elbow, wrist, bend, axis


def arm_markers(
    hand_length: float,
    height: float,
    side: int,
    shoulder: np.ndarray,
    elbow: np.ndarray,
    wrist: np.ndarray,
    bend: np.ndarray,
    axis: np.ndarray,
    hand_R: np.ndarray,
) -> np.ndarray:
    """The 9 arm markers of one side, in :data:`ARM_MARKERS` order.

    UPA is fixed in the upper-arm frame, AEL and AOL at the elbow, the five hand markers in the
    hand frame; FRA follows the forearm's pronation towards the back of the hand.

    Shape:
        inputs (T, 3) and hand_R (T, 3, 3) -> (T, 9, 3).
    """
    sigma = 2.0 * side - 1.0
    H = height
    lateral = sigma * unit(np.cross(bend, axis))  # elbow flexion axis, pointing away from the body
    fore_dir = unit(wrist - elbow)
    posterior = -sigma * np.cross(lateral, fore_dir)
    dorsal = -hand_R[..., 2]
    dorsal = dorsal - np.sum(dorsal * fore_dir, -1, keepdims=True) * fore_dir
    dorsal = np.where(np.linalg.norm(dorsal, axis=-1, keepdims=True) < 1e-3, lateral, dorsal)
    out = {
        "UPA": shoulder + 0.55 * (elbow - shoulder) + 0.028 * H * lateral,
        "AEL": elbow + 0.022 * H * lateral,
        "AOL": elbow - 0.018 * H * fore_dir + 0.010 * H * posterior,
        "FRA": elbow + 0.6 * (wrist - elbow) + 0.020 * H * unit(dorsal),
    }
    for name, (f, t, p) in _HAND_LOCAL.items():
        local = hand_length * np.array([f, -sigma * t, p])
        out[name] = wrist + hand_R @ local
    return np.stack([out[m] for m in ARM_MARKERS], axis=1)


def finger_angles(grasp: np.ndarray, closure: float, jitter: np.ndarray) -> np.ndarray:
    """The 19 finger angles of one hand from how far it is closed.

    Args:
        grasp (np.ndarray): 0 (open) … 1 (grasping), (T,).
        closure (float): how far the held object lets the fingers close, 0 … 1.
        jitter (np.ndarray): per-recording offsets of the angles, (19,) rad.

    Shape:
        (T, 19) rad, in ``KIT_FINGER_JOINTS`` order.
    """
    return _OPEN + jitter + (closure * grasp)[:, None] * (_CLOSED - _OPEN)
