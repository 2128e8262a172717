"""Unimanual masking: make a bimanual window look as if the person used one arm.

The paper (section "Method") masks "one arm and the objects the selected arm interacts with": the
arm's coordinates are set to the zero vector at every step and its object is frozen at one pose, so
that ``ȳ, x̄ = mask(y, x)``. Which pose the object is frozen at follows the authors' rules
(``data_formats.md`` A.10.9), with the intended rule for a release inside the window:

========================================  ==================================================
masked hand's contact over the window     object frozen at
========================================  ==================================================
never in contact                          nothing is frozen
in contact at every frame                 its pose at the start of the recording (``initial``)
starts free (picked up, maybe put down)   its pose at the window's first frame
starts held, free later (released)        its pose at the first frame without contact
========================================  ==================================================

Everything here is a pure function: inputs are never modified.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .skeleton import Skeleton, _check_side

__all__ = ["UnimanualObservation", "mask_unimanual", "frozen_frame"]


@dataclass(frozen=True)
class UnimanualObservation:
    """The result of :func:`mask_unimanual`.

    Attributes:
        human (np.ndarray): ȳ, the pose with the masked arm zeroed, (T, J, D).
        fingers (np.ndarray | None): finger angles with the masked hand zeroed, (T, 2, F).
        objects (np.ndarray): x̄, objects with the masked hand's object frozen, (T, N, K, D).
        side (int): the masked side, 0 left or 1 right.
        masked_object (int): index of the frozen object, or -1 when nothing was frozen.
    """

    human: np.ndarray
    fingers: np.ndarray | None
    objects: np.ndarray
    side: int
    masked_object: int


def frozen_frame(contact: np.ndarray) -> int | None:
    """Where the masked hand's object is frozen, given that hand's contact over the window.

    Args:
        contact (np.ndarray): object index per frame, -1 for no contact, (T,) int.

    Returns:
        ``None`` when the hand never touches an object; ``-1`` meaning "the pose at the start of
        the recording" when it holds the object throughout; otherwise the window frame to use.

    Raises:
        ValueError: if the hand touches more than one distinct object inside the window.
    """
    contact = np.asarray(contact)
    if contact.ndim != 1 or contact.shape[0] == 0:
        raise ValueError(f"contact: expected a non-empty (T,) array, got shape {contact.shape}")
    held = contact >= 0
    distinct = np.unique(contact[held])
    if distinct.size > 1:
        raise ValueError(
            f"contact: the masked hand touches {distinct.size} distinct objects "
            f"{distinct.tolist()} in one window; expected at most one"
        )
    if distinct.size == 0:
        return None
    if held.all():
        return -1
    if not held[0]:
        return 0
    return int(np.argmin(held))  # first frame without contact


def mask_unimanual(
    human: np.ndarray,
    objects: np.ndarray,
    contact: np.ndarray,
    side: int,
    skeleton: Skeleton,
    fingers: np.ndarray | None = None,
    initial_objects: np.ndarray | None = None,
) -> UnimanualObservation:
    """Mask the arm of ``side`` and freeze the object it handles (the paper's ``mask``).

    Args:
        human (np.ndarray): bimanual pose y over the window, (T, J, D).
        objects (np.ndarray): object markers x over the window, (T, N, K, D).
        contact (np.ndarray): per-hand contact over the window, an object index or -1, (T, 2).
        side (int): 0 masks the left arm, 1 the right.
        skeleton (Skeleton): names the arm joints of each side.
        fingers (np.ndarray | None): finger angles (T, 2, F); the masked hand's are zeroed.
        initial_objects (np.ndarray | None): object markers at the start of the recording,
            (N, K, D), used when the hand holds its object throughout; the window's first frame
            if omitted.

    Returns:
        UnimanualObservation: new arrays; the inputs are left untouched.

    Shape:
        human (T, J, D), objects (T, N, K, D), contact (T, 2), fingers (T, 2, F).

    Example:
        >>> import numpy as np
        >>> skel = Skeleton.kit_mmm()
        >>> y = np.ones((10, 53, 3)); x = np.ones((10, 2, 4, 3)); c = -np.ones((10, 2), int)
        >>> obs = mask_unimanual(y, x, c, side=1, skeleton=skel)
        >>> float(obs.human[:, skel.arm_index[1]].sum())
        0.0
    """
    human = np.asarray(human)
    objects = np.asarray(objects)
    contact = np.asarray(contact)
    side = _check_side(side)
    if human.ndim != 3 or human.shape[1] != skeleton.num_joints:
        raise ValueError(
            f"human: expected shape (T, {skeleton.num_joints}, D), got {human.shape}"
        )
    T = human.shape[0]
    if objects.ndim != 4 or objects.shape[0] != T:
        raise ValueError(f"objects: expected shape ({T}, N, K, D), got {objects.shape}")
    if contact.shape != (T, 2):
        raise ValueError(f"contact: expected shape ({T}, 2), got {contact.shape}")
    if not np.issubdtype(contact.dtype, np.integer):
        raise ValueError(f"contact: expected an integer array, got dtype {contact.dtype}")
    N = objects.shape[1]
    if contact.max(initial=-1) >= N or contact.min(initial=-1) < -1:
        raise ValueError(
            f"contact: values must lie in [-1, {N - 1}], got {contact.min()}..{contact.max()}"
        )
    if initial_objects is not None:  # checked even when unused, so a bad value fails every window
        initial_objects = np.asarray(initial_objects)
        if initial_objects.shape != objects.shape[1:]:
            raise ValueError(
                f"initial_objects: expected shape {objects.shape[1:]}, got {initial_objects.shape}"
            )

    masked_human = human.copy()
    masked_human[:, skeleton.arm_index[side].numpy()] = 0.0

    masked_fingers = None
    if fingers is not None:
        fingers = np.asarray(fingers)
        if fingers.ndim != 3 or fingers.shape[:2] != (T, 2):
            raise ValueError(f"fingers: expected shape ({T}, 2, F), got {fingers.shape}")
        masked_fingers = fingers.copy()
        masked_fingers[:, side] = 0.0

    masked_objects = objects.copy()
    hand = contact[:, side]
    frame = frozen_frame(hand)
    masked_object = -1
    if frame is not None:
        masked_object = int(hand[hand >= 0][0])
        if frame == -1:
            source = objects[0] if initial_objects is None else initial_objects
            pose = source[masked_object]
        else:
            pose = objects[frame, masked_object]
        masked_objects[:, masked_object] = pose
    return UnimanualObservation(masked_human, masked_fingers, masked_objects, side, masked_object)
