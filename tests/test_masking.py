"""mask_unimanual, frozen_frame: properties of the masking rules (data_formats.md A.10.8-9)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

from omm_pem import LEFT, RIGHT, Skeleton, frozen_frame, mask_unimanual

FAST = settings(max_examples=60, deadline=None, derandomize=True)


def bits(array: np.ndarray) -> np.ndarray:
    """The raw bytes of an array, so that -0.0 and 0.0 (or two NaNs) count as different."""
    return np.ascontiguousarray(array).view(np.uint8)


def expected_pose(objects, hand, initial):
    """The table of masking.py's docstring, written out case by case."""
    held = hand >= 0
    obj = int(hand[held][0])
    event(f"rule: {'held' if held.all() else 'starts free' if not held[0] else 'released'}")
    if held.all():  # held throughout
        return obj, (initial[obj] if initial is not None else objects[0, obj])
    if not held[0]:  # picked up (and maybe put down): the window's first frame
        return obj, objects[0, obj]
    first_free = int(np.flatnonzero(~held)[0])  # released (and maybe re-grasped)
    return obj, objects[first_free, obj]


@st.composite
def windows(draw, valid: bool = True):
    """A random window: a skeleton, poses, fingers, objects, and per-hand contact."""
    T = draw(st.integers(1 if valid else 2, 7))
    N = draw(st.integers(1 if valid else 2, 4))
    K = draw(st.integers(1, 3))
    skel = draw(st.sampled_from([Skeleton.kit_mmm(), Skeleton.bimacs(dims=3), Skeleton.bimacs()]))
    D = skel.dims
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    side = draw(st.sampled_from([LEFT, RIGHT]))
    contact = np.empty((T, 2), dtype=draw(st.sampled_from([np.int64, np.int32, np.int8])))
    for hand in (LEFT, RIGHT):
        obj = draw(st.integers(-1, N - 1))
        held = np.array(draw(st.lists(st.booleans(), min_size=T, max_size=T)))
        contact[:, hand] = np.where(held, obj, -1)
        if not valid and hand == side:  # a second distinct object somewhere else in the window
            a, b = draw(st.lists(st.integers(0, N - 1), min_size=2, max_size=2, unique=True))
            t1, t2 = draw(st.lists(st.integers(0, T - 1), min_size=2, max_size=2, unique=True))
            contact[t1, hand], contact[t2, hand] = a, b
    window = {
        "human": rng.normal(size=(T, skel.num_joints, D)),
        "objects": rng.normal(size=(T, N, K, D)),
        "contact": contact,
        "side": side,
        "skeleton": skel,
        "fingers": rng.normal(size=(T, 2, 19)) if draw(st.booleans()) else None,
        "initial_objects": rng.normal(size=(N, K, D)) if draw(st.booleans()) else None,
    }
    return window


@FAST
@given(window=windows())
def test_masking_properties(window):
    copies = {k: v.copy() for k, v in window.items() if isinstance(v, np.ndarray)}
    obs = mask_unimanual(**window)
    human, objects, contact, side = (window[k] for k in ("human", "objects", "contact", "side"))
    arm = window["skeleton"].arm_index[side].numpy()
    keep = window["skeleton"].arm_mask_numpy(side)

    # inputs not mutated, outputs are new arrays
    for key, copy in copies.items():
        np.testing.assert_array_equal(bits(window[key]), bits(copy), err_msg=key)
    for out, inp in ((obs.human, human), (obs.objects, objects), (obs.fingers, window["fingers"])):
        assert out is None or not np.shares_memory(out, inp)
    assert obs.side == side

    # the masked arm is zero at every step, every other joint bitwise untouched
    assert obs.human.shape == human.shape and obs.human.dtype == human.dtype
    assert np.all(obs.human[:, arm] == 0.0)
    np.testing.assert_array_equal(bits(obs.human[:, keep]), bits(human[:, keep]))

    # fingers: the masked hand zeroed, the other hand untouched
    if window["fingers"] is None:
        assert obs.fingers is None
    else:
        assert np.all(obs.fingers[:, side] == 0.0)
        other = window["fingers"][:, 1 - side]
        np.testing.assert_array_equal(bits(obs.fingers[:, 1 - side]), bits(other))

    # the handled object is frozen per the rules; every other object keeps its true motion
    hand = contact[:, side]
    frozen = None
    if np.any(hand >= 0):
        frozen, pose = expected_pose(objects, hand, window["initial_objects"])
        assert np.all(obs.objects[:, frozen] == pose[None]), "handled object not frozen per rule"
    assert obs.masked_object == (-1 if frozen is None else frozen)
    untouched = [n for n in range(objects.shape[1]) if n != frozen]
    np.testing.assert_array_equal(bits(obs.objects[:, untouched]), bits(objects[:, untouched]))


@FAST
@given(window=windows(valid=False))
def test_two_objects_in_the_masked_hand_raise(window):
    with pytest.raises(ValueError, match="distinct objects"):
        mask_unimanual(**window)
    window["side"] = 1 - window["side"]  # the unmasked hand may touch several objects
    assert mask_unimanual(**window).side == window["side"]


@pytest.mark.parametrize(
    "pattern, frame",
    [
        ([-1, -1, -1, -1], None),  # never in contact
        ([2, 2, 2, 2], -1),  # held throughout: pose at the start of the recording
        ([-1, -1, 2, 2], 0),  # picked up
        ([-1, 2, 2, -1], 0),  # picked up and put down
        ([-1, 2, -1, 2], 0),  # starts free, whatever follows
        ([2, 2, -1, -1], 2),  # released: the first frame without contact
        ([2, -1, -1, 2], 1),  # released and re-grasped
        ([2, 2, 2, -1], 3),
        ([0], -1),
        ([-1], None),
    ],
)
def test_frozen_frame_rules(pattern, frame):
    assert frozen_frame(np.array(pattern)) == frame


def test_held_throughout_uses_initial_objects_or_first_frame():
    skel = Skeleton.bimacs()
    rng = np.random.default_rng(0)
    human, objects = rng.normal(size=(5, 15, 2)), rng.normal(size=(5, 3, 1, 2))
    initial = rng.normal(size=(3, 1, 2))
    contact = np.array([[1, -1]] * 5)
    obs = mask_unimanual(human, objects, contact, LEFT, skel, initial_objects=initial)
    assert obs.masked_object == 1 and np.all(obs.objects[:, 1] == initial[1])
    obs = mask_unimanual(human, objects, contact, LEFT, skel)
    assert np.all(obs.objects[:, 1] == objects[0, 1])
    obs = mask_unimanual(human, objects, contact, RIGHT, skel, initial_objects=initial)
    assert obs.masked_object == -1 and np.array_equal(obs.objects, objects)


def test_frozen_frame_errors():
    with pytest.raises(ValueError, match="non-empty"):
        frozen_frame(np.array([], dtype=int))
    with pytest.raises(ValueError, match=r"expected a non-empty \(T,\) array, got shape \(2, 2\)"):
        frozen_frame(np.zeros((2, 2), dtype=int))
    with pytest.raises(ValueError, match=r"2 distinct objects \[0, 3\]"):
        frozen_frame(np.array([0, -1, 3]))


def _valid():
    skel = Skeleton.kit_mmm()
    return {
        "human": np.ones((4, 53, 3)),
        "objects": np.ones((4, 2, 4, 3)),
        "contact": np.array([[0, -1]] * 4),
        "side": LEFT,
        "skeleton": skel,
    }


@pytest.mark.parametrize(
    "change, match",
    [
        ({"side": 2}, "side"),
        ({"side": -1}, "side"),
        ({"side": "left"}, "side"),
        ({"side": 1.0}, "side"),
        ({"side": True}, "side"),
        ({"human": np.ones((4, 52, 3))}, r"human: expected shape \(T, 53, D\)"),
        ({"human": np.ones((53, 3))}, "human"),
        ({"objects": np.ones((3, 2, 4, 3))}, r"objects: expected shape \(4, N, K, D\)"),
        ({"objects": np.ones((4, 2, 3))}, "objects"),
        ({"contact": np.zeros((4, 3), dtype=int)}, r"contact: expected shape \(4, 2\)"),
        ({"contact": np.zeros(4, dtype=int)}, "contact"),
        ({"contact": np.zeros((4, 2))}, "integer array, got dtype float64"),
        ({"contact": np.zeros((4, 2), dtype=bool)}, "integer array, got dtype bool"),
        ({"contact": np.full((4, 2), 2)}, r"values must lie in \[-1, 1\]"),
        ({"contact": np.full((4, 2), -2)}, r"values must lie in \[-1, 1\]"),
        ({"fingers": np.ones((4, 3, 19))}, r"fingers: expected shape \(4, 2, F\)"),
        ({"fingers": np.ones((4, 2))}, "fingers"),
        ({"initial_objects": np.ones((2, 4, 2))}, r"initial_objects: expected shape \(2, 4, 3\)"),
        ({"initial_objects": np.ones((4, 3))}, "initial_objects"),
    ],
)
def test_bad_inputs_raise(change, match):
    kwargs = {**_valid(), **change}
    with pytest.raises(ValueError, match=match):
        mask_unimanual(**kwargs)


def test_bad_initial_objects_raise_even_when_not_needed():
    kwargs = {**_valid(), "contact": -np.ones((4, 2), dtype=int)}  # nothing to freeze
    with pytest.raises(ValueError, match="initial_objects"):
        mask_unimanual(**kwargs, initial_objects=np.ones((3, 4, 3)))
