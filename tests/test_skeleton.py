"""Skeleton: KIT MMM and bimacs presets (data_formats.md A.5, B), the masks m_s and m, errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from omm_pem import LEFT, RIGHT, Skeleton
from omm_pem.skeleton import BIMACS_JOINTS, KIT_FINGER_JOINTS, KIT_MMM_MARKERS

FAST = settings(max_examples=25, deadline=None, derandomize=True)

# Facts from data_formats.md A.5 (the authors' kit_mocap_variables.py).
KIT_LEFT_ARM = [24, 3, 5, 10, 13, 14, 15, 25, 26]
KIT_RIGHT_ARM = [48, 27, 29, 34, 37, 38, 39, 49, 50]
KIT_HANDS = [13, 14, 15, 25, 26, 37, 38, 39, 49, 50]


def test_kit_mmm_markers_and_arms():
    skel = Skeleton.kit_mmm()
    assert skel.name == "kit_mmm" and skel.num_joints == 53 and skel.dims == 3
    assert skel.joint_names == KIT_MMM_MARKERS and list(KIT_MMM_MARKERS) == sorted(KIT_MMM_MARKERS)
    assert skel.num_arm_joints == 9
    assert skel.arm_index.tolist() == [KIT_LEFT_ARM, KIT_RIGHT_ARM]
    assert skel.arm_index.dtype == torch.long
    assert [skel.joint_names[i] for i in KIT_LEFT_ARM] == [
        "LUPA", "LAEL", "LAOL", "LFRA", "LHPS", "LHTS", "LIFD", "LWPS", "LWTS",
    ]  # fmt: skip
    assert skel.hand_index.flatten().tolist() == KIT_HANDS
    for shoulder in ("LSHO", "RSHO"):
        assert skel.index(shoulder) not in skel.arm_index.flatten().tolist()
    assert (skel.index("LSHO"), skel.index("RSHO")) == (20, 44)


def test_kit_mmm_fingers():
    skel = Skeleton.kit_mmm()
    assert skel.num_fingers == 19 and skel.finger_names == KIT_FINGER_JOINTS
    assert len(set(skel.finger_names)) == 19
    left, right = skel.finger_joint_names(LEFT), skel.finger_joint_names(RIGHT)
    assert left[0] == "LeftFingerJoint11z_joint" and right[-1] == "RightFingerJoint51x_joint"
    assert len(left) == len(right) == 19
    bare = Skeleton.kit_mmm(fingers=False)
    assert bare.num_fingers == 0 and bare.arm_index.tolist() == skel.arm_index.tolist()


def test_synthetic_is_kit_mmm_and_presets_by_name():
    assert Skeleton.synthetic() == Skeleton.kit_mmm()
    assert hash(Skeleton.synthetic()) == hash(Skeleton.kit_mmm())
    assert Skeleton.preset("kit_mmm", fingers=False) == Skeleton.kit_mmm(fingers=False)
    assert Skeleton.preset("bimacs", dims=3) == Skeleton.bimacs(dims=3)
    assert Skeleton.preset("synthetic") == Skeleton.kit_mmm()
    with pytest.raises(ValueError, match="unknown skeleton preset 'mano'"):
        Skeleton.preset("mano")


def test_bimacs_joints_and_arms():
    skel = Skeleton.bimacs()
    assert skel.num_joints == 15 and skel.joint_names == BIMACS_JOINTS and skel.dims == 2
    assert skel.arm_index.tolist() == [[1, 5], [10, 14]]
    assert [skel.joint_names[i] for i in (1, 5, 10, 14)] == ["LElbow", "LWrist", "RElbow", "RWrist"]
    assert skel.hand_index.tolist() == [[5], [14]]
    assert skel.num_fingers == 0 and Skeleton.bimacs(dims=3).dims == 3
    for shoulder in ("LShoulder", "RShoulder"):
        assert skel.index(shoulder) not in skel.arm_index.flatten().tolist()


@pytest.mark.parametrize("skel", [Skeleton.kit_mmm(), Skeleton.bimacs()], ids=["kit", "bimacs"])
def test_masks_m_s_and_m(skel):
    J = skel.num_joints
    for side in (LEFT, RIGHT):
        keep = skel.arm_mask(side)
        assert keep.shape == (J,) and keep.dtype == torch.bool
        assert (~keep).nonzero().flatten().tolist() == sorted(skel.arm_index[side].tolist())
        np.testing.assert_array_equal(skel.arm_mask_numpy(side), keep.numpy())
    both = skel.both_arms_mask()
    assert torch.equal(both, skel.arm_mask(LEFT) & skel.arm_mask(RIGHT))
    assert int(both.sum()) == J - 2 * skel.num_arm_joints


@pytest.mark.parametrize("skel", [Skeleton.kit_mmm(), Skeleton.bimacs()], ids=["kit", "bimacs"])
def test_bones_name_existing_joints(skel):
    bones = skel.bone_index
    assert bones.ndim == 2 and bones.shape[1] == 2 and bones.shape[0] == len(skel.bones) > 0
    assert bones.min() >= 0 and bones.max() < skel.num_joints
    assert np.all(bones[:, 0] != bones[:, 1])


@FAST
@given(data=st.data(), J=st.integers(2, 12))
def test_masks_of_any_skeleton(data, J):
    names = tuple(f"j{i}" for i in range(J))
    A = data.draw(st.integers(1, J // 2))
    order = data.draw(st.permutations(names))
    arms = (tuple(order[:A]), tuple(order[A : 2 * A]))
    skel = Skeleton("custom", names, arms, ((arms[0][0],), (arms[1][0],)))
    for side in (LEFT, RIGHT):
        removed = {names[i] for i in (~skel.arm_mask(side)).nonzero().flatten().tolist()}
        assert removed == set(arms[side])
        assert [names[i] for i in skel.arm_index[side].tolist()] == list(arms[side])
    assert int(skel.both_arms_mask().sum()) == J - 2 * A


def test_bad_skeletons_raise():
    names = ("a", "b", "c", "d")
    with pytest.raises(ValueError, match="joint_names: names must be unique"):
        Skeleton("x", ("a", "a", "b"), (("a",), ("b",)), (("a",), ("b",)))
    with pytest.raises(ValueError, match=r"arm_joints\[1\]: unknown joints \['z'\]"):
        Skeleton("x", names, (("a",), ("z",)), (("a",), ("b",)))
    with pytest.raises(ValueError, match=r"hand_joints\[0\]"):
        Skeleton("x", names, (("a",), ("b",)), (("q",), ("b",)))
    with pytest.raises(ValueError, match="arm_joints: expected \\(left, right\\), got 3 groups"):
        Skeleton("x", names, (("a",), ("b",), ("c",)), (("a",), ("b",)))
    with pytest.raises(ValueError, match="same number of joints, got 2 and 1"):
        Skeleton("x", names, (("a", "c"), ("b",)), (("a",), ("b",)))
    with pytest.raises(ValueError, match="dims: expected 2 or 3, got 4"):
        Skeleton("x", names, (("a",), ("b",)), (("a",), ("b",)), dims=4)


@pytest.mark.parametrize("side", [2, -1, "left", None, 1.0, True])
def test_bad_side_raises(side):
    skel = Skeleton.kit_mmm()
    with pytest.raises(ValueError, match="side: expected 0 \\(left\\) or 1 \\(right\\)"):
        skel.arm_mask(side)
    with pytest.raises(ValueError, match="side"):
        skel.finger_joint_names(side)


def test_numpy_integer_side_is_accepted():
    skel = Skeleton.kit_mmm()
    assert torch.equal(skel.arm_mask(np.int64(1)), skel.arm_mask(RIGHT))


def test_unknown_joint_raises():
    with pytest.raises(ValueError, match="'LELB' is not a joint of skeleton 'kit_mmm'"):
        Skeleton.kit_mmm().index("LELB")
