"""Skeletons: joint names, the arm joints of each side, and presets for the supported bodies.

The arm of side ``s`` is the set of joints that the paper's masks remove (``m_s`` is 0 there,
section "Human Pose Ensemble Module"): from below the shoulder to the fingers. Side 0 is left and
side 1 is right throughout the library.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import torch

__all__ = ["Skeleton", "KIT_MMM_MARKERS", "KIT_FINGER_JOINTS", "BIMACS_JOINTS", "LEFT", "RIGHT"]

LEFT = 0
RIGHT = 1

#: The 53 markers of the KIT MMM reference marker set, in the alphabetical order of the files.
KIT_MMM_MARKERS: tuple[str, ...] = (
    "C7", "CLAV", "L3", "LAEL", "LANK", "LAOL", "LASI", "LBAK", "LBHD", "LFHD", "LFRA", "LHEE",
    "LHIP", "LHPS", "LHTS", "LIFD", "LKNE", "LMT1", "LMT5", "LPSI", "LSHO", "LTHI", "LTIP", "LTOE",
    "LUPA", "LWPS", "LWTS", "RAEL", "RANK", "RAOL", "RASI", "RBAK", "RBHD", "RFHD", "RFRA", "RHEE",
    "RHIP", "RHPS", "RHTS", "RIFD", "RKNE", "RMT1", "RMT5", "RPSI", "RSHO", "RTHI", "RTIP", "RTOE",
    "RUPA", "RWPS", "RWTS", "STRN", "T10",
)  # fmt: skip

#: Finger joint codes of one MMM hand, in file order: joint ``{Left|Right}FingerJoint<code>``.
KIT_FINGER_JOINTS: tuple[str, ...] = (
    "11z", "12y", "13y", "11y", "21y", "22y", "23y", "21x", "31y", "32y", "33y", "41y", "42y",
    "43y", "41x", "51y", "52y", "53y", "51x",
)  # fmt: skip

_KIT_ARM = ("UPA", "AEL", "AOL", "FRA", "HPS", "HTS", "IFD", "WPS", "WTS")
_KIT_HAND = ("HPS", "HTS", "IFD", "WPS", "WTS")
_KIT_BONES_ONE_SIDE = (
    ("SHO", "UPA"), ("UPA", "AEL"), ("AEL", "FRA"), ("AOL", "FRA"), ("FRA", "WTS"),
    ("FRA", "WPS"), ("WTS", "HTS"), ("WPS", "HPS"), ("HTS", "IFD"), ("HPS", "IFD"),
    ("ASI", "THI"), ("THI", "KNE"), ("KNE", "TIP"), ("TIP", "ANK"), ("ANK", "HEE"), ("ANK", "MT5"),
    ("MT5", "TOE"), ("MT1", "TOE"), ("FHD", "BHD"), ("ASI", "PSI"), ("SHO", "BAK"),
)  # fmt: skip
_KIT_BONES_CENTRE = (
    ("LSHO", "CLAV"), ("RSHO", "CLAV"), ("CLAV", "STRN"), ("C7", "T10"), ("T10", "L3"),
    ("LSHO", "C7"), ("RSHO", "C7"), ("LFHD", "RFHD"), ("LBHD", "RBHD"), ("LASI", "RASI"),
    ("LPSI", "RPSI"), ("STRN", "LASI"), ("STRN", "RASI"), ("L3", "LPSI"), ("L3", "RPSI"),
)  # fmt: skip

#: The 15 OpenPose joints of the KIT RGBD (bimacs) body, in the authors' order.
BIMACS_JOINTS: tuple[str, ...] = (
    "LEar", "LElbow", "LEye", "LHip", "LShoulder", "LWrist", "MidHip", "Neck", "Nose", "REar",
    "RElbow", "REye", "RHip", "RShoulder", "RWrist",
)  # fmt: skip
_BIMACS_BONES = (
    ("LHip", "MidHip"), ("MidHip", "Neck"), ("Neck", "LShoulder"), ("LShoulder", "LElbow"),
    ("LElbow", "LWrist"), ("RHip", "MidHip"), ("Neck", "RShoulder"), ("RShoulder", "RElbow"),
    ("RElbow", "RWrist"), ("Neck", "Nose"), ("Nose", "LEye"), ("LEye", "LEar"), ("Nose", "REye"),
    ("REye", "REar"),
)  # fmt: skip


def _check_side(side: object) -> int:
    """``side`` as 0 or 1; bools and floats are refused because numpy and torch would index with
    them silently (``True`` as a mask, ``1.0`` as an error far from the call)."""
    if isinstance(side, bool) or not isinstance(side, (int, np.integer)) or side not in (0, 1):
        raise ValueError(f"side: expected 0 (left) or 1 (right), got {side!r}")
    return int(side)


@dataclass(frozen=True)
class Skeleton:
    """Names of a body's joints and which of them form each arm.

    Args:
        name (str): Preset name, e.g. ``"kit_mmm"``.
        joint_names (tuple[str, ...]): The J joint or marker names, in tensor order.
        arm_joints (tuple[tuple[str, ...], tuple[str, ...]]): Joints of the left and the right arm,
            the ones the masks m_l and m_r remove. Both sides have the same length A.
        hand_joints (tuple[tuple[str, ...], tuple[str, ...]]): Joints of each hand, used to
            estimate contact from proximity.
        finger_names (tuple[str, ...]): Names of the F finger angles of one hand (empty: none).
        dims (int): Coordinates per joint D (3, or 2 for image keypoints).
        bones (tuple[tuple[str, str], ...]): Pairs of joints drawn as segments by the viewer.

    Example:
        >>> skel = Skeleton.kit_mmm()
        >>> skel.num_joints, skel.arm_index.shape
        (53, torch.Size([2, 9]))
    """

    name: str
    joint_names: tuple[str, ...]
    arm_joints: tuple[tuple[str, ...], tuple[str, ...]]
    hand_joints: tuple[tuple[str, ...], tuple[str, ...]]
    finger_names: tuple[str, ...] = ()
    dims: int = 3
    bones: tuple[tuple[str, str], ...] = field(default=(), compare=False)

    def __post_init__(self) -> None:
        names = set(self.joint_names)
        if len(names) != len(self.joint_names):
            raise ValueError(f"joint_names: names must be unique, got {self.joint_names}")
        for group_name in ("arm_joints", "hand_joints"):
            group = getattr(self, group_name)
            if len(group) != 2:
                raise ValueError(f"{group_name}: expected (left, right), got {len(group)} groups")
            for side, joints in enumerate(group):
                unknown = [j for j in joints if j not in names]
                if unknown:
                    raise ValueError(
                        f"{group_name}[{side}]: unknown joints {unknown}; expected names from "
                        f"joint_names of skeleton {self.name!r}"
                    )
        if len(self.arm_joints[0]) != len(self.arm_joints[1]):
            raise ValueError(
                f"arm_joints: both arms need the same number of joints, got "
                f"{len(self.arm_joints[0])} and {len(self.arm_joints[1])}"
            )
        if self.dims not in (2, 3):
            raise ValueError(f"dims: expected 2 or 3, got {self.dims}")

    # -- sizes ------------------------------------------------------------------------------
    @property
    def num_joints(self) -> int:
        """J, the number of joints."""
        return len(self.joint_names)

    @property
    def num_arm_joints(self) -> int:
        """A, the number of joints in one arm."""
        return len(self.arm_joints[0])

    @property
    def num_fingers(self) -> int:
        """F, the number of finger angles per hand (0 when the body has none)."""
        return len(self.finger_names)

    # -- indices and masks -------------------------------------------------------------------
    def index(self, joint: str) -> int:
        """Position of ``joint`` in :attr:`joint_names`."""
        try:
            return self.joint_names.index(joint)
        except ValueError:
            raise ValueError(
                f"joint: {joint!r} is not a joint of skeleton {self.name!r}"
            ) from None

    @cached_property
    def arm_index(self) -> torch.Tensor:
        """Arm joint indices per side.

        Shape:
            (2, A) long; row 0 left, row 1 right.
        """
        return torch.tensor([[self.index(j) for j in arm] for arm in self.arm_joints])

    @cached_property
    def hand_index(self) -> torch.Tensor:
        """Hand joint indices per side, (2, H) long."""
        return torch.tensor([[self.index(j) for j in hand] for hand in self.hand_joints])

    def arm_mask(self, side: int) -> torch.Tensor:
        """The paper's m_s: True for the joints kept when the arm of ``side`` is masked.

        Shape:
            (J,) bool.
        """
        side = _check_side(side)
        keep = torch.ones(self.num_joints, dtype=torch.bool)
        keep[self.arm_index[side]] = False
        return keep

    def both_arms_mask(self) -> torch.Tensor:
        """The paper's m: True for the joints kept when both arms are masked, (J,) bool."""
        return self.arm_mask(LEFT) & self.arm_mask(RIGHT)

    def arm_mask_numpy(self, side: int) -> np.ndarray:
        """:meth:`arm_mask` as a numpy array, for the data pipeline."""
        return self.arm_mask(side).numpy()

    @cached_property
    def bone_index(self) -> np.ndarray:
        """Bones as index pairs, (E, 2) int."""
        return np.array([(self.index(a), self.index(b)) for a, b in self.bones], dtype=np.int64)

    def finger_joint_names(self, side: int) -> tuple[str, ...]:
        """Full MMM names of the finger joints of one hand."""
        prefix = ("Left", "Right")[_check_side(side)]
        return tuple(f"{prefix}FingerJoint{code}_joint" for code in self.finger_names)

    # -- presets -----------------------------------------------------------------------------
    @classmethod
    def kit_mmm(cls, fingers: bool = True) -> Skeleton:
        """The KIT MMM 53-marker body; arms of 9 markers each (shoulder kept), 19 finger angles."""
        bones = tuple(
            (side + a, side + b) for side in ("L", "R") for a, b in _KIT_BONES_ONE_SIDE
        ) + _KIT_BONES_CENTRE
        return cls(
            name="kit_mmm",
            joint_names=KIT_MMM_MARKERS,
            arm_joints=(tuple("L" + m for m in _KIT_ARM), tuple("R" + m for m in _KIT_ARM)),
            hand_joints=(tuple("L" + m for m in _KIT_HAND), tuple("R" + m for m in _KIT_HAND)),
            finger_names=KIT_FINGER_JOINTS if fingers else (),
            dims=3,
            bones=bones,
        )

    @classmethod
    def bimacs(cls, dims: int = 2) -> Skeleton:
        """The 15-joint OpenPose body of KIT RGBD; arms = [Elbow, Wrist]; no finger angles.

        ``dims=2`` for image keypoints as released, ``dims=3`` after lifting through depth.
        """
        return cls(
            name="bimacs",
            joint_names=BIMACS_JOINTS,
            arm_joints=(("LElbow", "LWrist"), ("RElbow", "RWrist")),
            hand_joints=(("LWrist",), ("RWrist",)),
            finger_names=(),
            dims=dims,
            bones=_BIMACS_BONES,
        )

    @classmethod
    def synthetic(cls, fingers: bool = True) -> Skeleton:
        """The synthetic generator's body: it carries the KIT MMM marker set, so it *is* kit_mmm."""
        return cls.kit_mmm(fingers=fingers)

    @classmethod
    def preset(cls, name: str, **kwargs) -> Skeleton:
        """A preset by name: ``"kit_mmm"``, ``"bimacs"`` or ``"synthetic"``."""
        presets = {"kit_mmm": cls.kit_mmm, "bimacs": cls.bimacs, "synthetic": cls.synthetic}
        if name not in presets:
            raise ValueError(
                f"name: unknown skeleton preset {name!r}; expected one of {sorted(presets)}"
            )
        return presets[name](**kwargs)
