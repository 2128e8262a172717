"""The procedural MMM body: marker layout from segment lengths, standing at the sideboard.

Segment lengths and landmark heights are fractions of the subject's height H (Drillis & Contini, as
in Winter's tables; ``data_formats.md`` A.12), varied by a few per cent per subject. The body frame
has x to the subject's right, y forward (towards the table) and z up, with its origin on the floor
between the feet. The legs stand still apart from a small pelvic sway; the upper body leans forward
about the lumbar spine, turns towards the working hand and sways; the head looks down at the table.
The arms are not placed here (see ``ik.py``): this module gives their shoulder joint centres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...skeleton import KIT_MMM_MARKERS
from .geometry import rot_x, rot_z, rotation_about

__all__ = ["Body", "BodyMotion", "TRUNK_MARKERS", "subject_height"]

# Rest marker positions as fractions of H: (x for the right side, y, z); mirrored for the left.
_SIDED = {
    "FHD": (0.032, 0.055, 0.955), "BHD": (0.035, -0.060, 0.945), "BAK": (0.070, -0.085, 0.750),
    "ASI": (0.065, 0.060, 0.560), "PSI": (0.030, -0.075, 0.575), "THI": (0.085, 0.015, 0.410),
    "KNE": (0.072, 0.010, 0.285), "TIP": (0.060, 0.030, 0.160), "ANK": (0.068, -0.005, 0.039),
    "HEE": (0.055, -0.040, 0.020), "MT1": (0.035, 0.095, 0.012), "MT5": (0.085, 0.075, 0.012),
    "TOE": (0.058, 0.125, 0.018),
}  # fmt: skip
_CENTRE = {
    "C7": (0.0, -0.045, 0.835), "CLAV": (0.0, 0.045, 0.815), "STRN": (0.0, 0.075, 0.720),
    "T10": (0.0, -0.075, 0.690), "L3": (0.0, -0.070, 0.600),
}  # fmt: skip
_HEAD = ("FHD", "BHD")
_UPPER = ("SHO", "BAK", "C7", "CLAV", "STRN", "T10", "L3")
# Share of the pelvic sway each lower-body marker follows (feet stay planted).
_SWAY_SHARE = {"ASI": 1.0, "PSI": 1.0, "HIP": 1.0, "THI": 0.75, "KNE": 0.5, "TIP": 0.25}
_PIVOT = (0.0, -0.01, 0.575)  # lumbar spine, where the upper body bends
_NECK = (0.0, -0.02, 0.840)

#: Every marker that is not on an arm: the body places these, the arm IK the other 18.
TRUNK_MARKERS: tuple[str, ...] = tuple(
    m for m in KIT_MMM_MARKERS if m[1:] not in ("UPA", "AEL", "AOL", "FRA", "HPS", "HTS", "IFD", "WPS", "WTS")
)


def subject_height(subject: int) -> float:
    """Height in mm of synthetic subject ``subject``: spread over 1.5–1.95 m by a golden-ratio walk."""
    return 1500.0 + 450.0 * ((0.5 + 0.6180339887 * subject) % 1.0)


@dataclass(frozen=True)
class Body:
    """Anthropometrics of one synthetic subject.

    Attributes:
        subject (int): subject index; the body depends on it alone.
        height (float): H in mm.
        upper_arm (float): shoulder to elbow, mm (≈ 0.186 H).
        forearm (float): elbow to wrist, mm (≈ 0.146 H).
        hand (float): wrist to fingertip, mm (≈ 0.108 H).
        shoulder_width (float): biacromial width, mm (≈ 0.259 H).
        hip_width (float): mm (≈ 0.191 H).
    """

    subject: int
    height: float
    upper_arm: float
    forearm: float
    hand: float
    shoulder_width: float
    hip_width: float

    @classmethod
    def for_subject(cls, subject: int) -> Body:
        """The body of subject ``subject`` (deterministic)."""
        if isinstance(subject, bool) or not isinstance(subject, (int, np.integer)) or subject < 0:
            raise ValueError(f"subject: expected a non-negative int, got {subject!r}")
        rng = np.random.default_rng([0x5B0D, int(subject)])
        H = subject_height(int(subject))
        f = rng.uniform(0.96, 1.04, size=5)
        return cls(int(subject), H, 0.186 * H * f[0], 0.146 * H * f[1], 0.108 * H * f[2],
                   0.259 * H * f[3], 0.191 * H * f[4])  # fmt: skip

    @property
    def reach(self) -> float:
        """Shoulder-to-wrist length of a straight arm, mm."""
        return self.upper_arm + self.forearm

    def rest_markers(self) -> dict[str, np.ndarray]:
        """Trunk, head and leg markers standing upright, in the body frame, mm."""
        H = self.height
        out = {k: np.array(v) * H for k, v in _CENTRE.items()}
        for sign, side in ((-1.0, "L"), (1.0, "R")):
            for name, (x, y, z) in _SIDED.items():
                out[side + name] = np.array([sign * x, y, z]) * H
            out[side + "SHO"] = np.array([sign * self.shoulder_width / 2, -0.005 * H, 0.818 * H])
            out[side + "HIP"] = np.array([sign * self.hip_width / 2, 0.0, 0.530 * H])
        return out

    def rest_shoulder_joints(self) -> np.ndarray:
        """Glenohumeral joint centres (left, right), about 0.03 H below the acromion, (2, 3)."""
        H = self.height
        return np.array([[s * (self.shoulder_width / 2 - 0.012 * H), -0.005 * H, 0.788 * H] for s in (-1, 1)])


@dataclass(frozen=True)
class BodyMotion:
    """How the body stands and moves over a recording.

    Attributes:
        root (np.ndarray): body-frame origin in the world, (3,) mm.
        yaw (float): heading of the body about the world z axis, rad (0 faces world +y).
        pitch (np.ndarray): forward lean of the upper body, (T,) rad.
        turn (np.ndarray): rotation of the upper body about its vertical, (T,) rad (+ turns right).
        roll (np.ndarray): sideways tilt of the upper body, (T,) rad.
        head_pitch (np.ndarray): extra downward tilt of the head, (T,) rad.
        sway (np.ndarray): pelvic translation in the body frame, (T, 3) mm.
    """

    root: np.ndarray
    yaw: float
    pitch: np.ndarray
    turn: np.ndarray
    roll: np.ndarray
    head_pitch: np.ndarray
    sway: np.ndarray

    def upper_rotation(self) -> np.ndarray:
        """Rotation of the upper body in the body frame, (T, 3, 3)."""
        roll = rotation_about(np.array([0.0, 1.0, 0.0]), self.roll)
        return rot_z(-self.turn) @ rot_x(-self.pitch) @ roll

    def place(self, body: Body) -> tuple[np.ndarray, np.ndarray]:
        """Trunk, head and leg markers in the world, and the shoulder joint centres.

        Returns:
            The :data:`TRUNK_MARKERS` in that order, (T, 35, 3), and the shoulder joint centres
            (T, 2, 3) (left, right), world mm.
        """
        H = body.height
        rest = body.rest_markers()
        m = np.stack([rest[n] for n in TRUNK_MARKERS])  # (M, 3)
        base = [n if n == "L3" or n[0] not in "LR" else n[1:] for n in TRUNK_MARKERS]
        in_head = np.array([b in _HEAD for b in base])
        in_upper = np.array([b in _UPPER for b in base])
        share = np.array([_SWAY_SHARE.get(b, 0.0) for b in base])
        upper = self.upper_rotation()  # (T, 3, 3)
        head = upper @ rot_x(-self.head_pitch)
        pivot, neck = np.array(_PIVOT) * H, np.array(_NECK) * H
        local = m[None] + share[None, :, None] * self.sway[:, None]  # legs and pelvis  (T, M, 3)
        rotated = pivot + np.einsum("tij,mj->tmi", upper, m[in_upper] - pivot)
        local[:, in_upper] = rotated + self.sway[:, None]
        nod = np.einsum("tij,mj->tmi", head, m[in_head] - neck)
        local[:, in_head] = (pivot + upper @ (neck - pivot))[:, None] + nod + self.sway[:, None]
        gh = body.rest_shoulder_joints() - pivot
        shoulders = pivot + np.einsum("tij,mj->tmi", upper, gh) + self.sway[:, None]
        heading = rot_z(np.array(self.yaw))
        return local @ heading.T + self.root, shoulders @ heading.T + self.root
