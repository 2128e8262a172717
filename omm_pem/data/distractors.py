"""Distractors: objects borrowed from other recordings and frozen (``data_formats.md`` A.10.7).

For every window the authors add the objects of one donor recording whose main action shares no
object with the current one (``DISJOINT_ACTIONS``); when no recording qualifies, any recording whose
objects are disjoint from the current ones will do. The donor's objects are taken at the donor's
time 0, centred on the donor's table at time 0, and repeated over every frame: they never move.

The project's choices on top of the authors' (stated in ``docs/data_windows.md``):

- at most ``max_distractors`` objects (the paper's "maximum limit of four") and the free slots;
  when the donor has more, a random subset is kept in the donor's order;
- an object whose name or class already appears in the scene is never added (the authors assert
  instead), so names and classes are never shared;
- the draw is a pure function of a seeded generator, so evaluation is reproducible.
"""

from __future__ import annotations

from collections.abc import Sequence as SequenceOf
from dataclasses import dataclass

import numpy as np

from .vocab import DISJOINT_ACTIONS
from .windows import PreparedSequence

__all__ = ["DistractorSet", "donor_candidates", "draw_distractors"]


@dataclass(frozen=True)
class DistractorSet:
    """M objects of one donor recording, frozen at its time 0.

    Attributes:
        source (str): the donor recording's name.
        names (tuple[str, ...]): the donor's instance names.
        poses (np.ndarray): (M, K, D) float32, model units, centred on the donor's table.
        class_ids (np.ndarray): (M,) int64.
        bps (np.ndarray | None): (M, P) float32.
    """

    source: str
    names: tuple[str, ...]
    poses: np.ndarray
    class_ids: np.ndarray
    bps: np.ndarray | None = None

    @classmethod
    def take(cls, donor: PreparedSequence, index: np.ndarray) -> DistractorSet:
        """Objects ``index`` of ``donor``, kept in the donor's order."""
        index = np.sort(np.asarray(index, dtype=np.int64))
        bps = None if donor.bps is None else donor.bps[index]
        names = tuple(donor.names[i] for i in index)
        return cls(donor.name, names, donor.initial[index], donor.class_ids[index], bps)

    def __len__(self) -> int:
        return len(self.names)


def _addable(scene: PreparedSequence, donor: PreparedSequence) -> tuple[np.ndarray, bool]:
    """The donor's objects that may join the scene, and whether the two object sets are disjoint.

    An object may join when its name and class are new to the scene and to the objects already
    taken from the donor (two instances of one class would be duplicate classes, A.10.7).
    """
    names, classes = set(scene.names), set(scene.class_ids.tolist())
    disjoint = names.isdisjoint(donor.names) and classes.isdisjoint(donor.class_ids.tolist())
    keep = []
    for i, (name, cls) in enumerate(zip(donor.names, donor.class_ids.tolist(), strict=True)):
        if name not in names and cls not in classes:
            keep.append(i)
            classes.add(cls)
    return np.array(keep, dtype=np.int64), disjoint


def donor_candidates(prepared: SequenceOf[PreparedSequence]) -> list[list[tuple[int, np.ndarray]]]:
    """For each recording, the recordings that may donate distractors and what each can give.

    A donor must be another recording with the same marker layout (K, D) and at least one object
    whose name and class are new to the scene. Donors whose main action is listed in
    ``DISJOINT_ACTIONS`` for the scene's action are preferred; if none is left, every donor with
    disjoint object names and classes qualifies.

    Returns:
        list: per recording, ``(donor index, addable object indices)`` pairs (possibly empty).
    """
    signature = [(p.names, tuple(p.class_ids.tolist()), p.objects.shape[2:]) for p in prepared]
    memo: dict[tuple, tuple[np.ndarray, bool]] = {}
    result: list[list[tuple[int, np.ndarray]]] = []
    for i, scene in enumerate(prepared):
        allowed = DISJOINT_ACTIONS.get(scene.task, ())
        preferred, fallback = [], []
        for j, donor in enumerate(prepared):
            if j == i or donor.name == scene.name or signature[j][2] != signature[i][2]:
                continue
            key = (signature[i], signature[j])
            if key not in memo:
                memo[key] = _addable(scene, donor)
            addable, disjoint = memo[key]
            if addable.size and donor.task in allowed:
                preferred.append((j, addable))
            if addable.size and disjoint:
                fallback.append((j, addable))
        result.append(preferred or fallback)
    return result


def draw_distractors(
    prepared: SequenceOf[PreparedSequence],
    candidates: SequenceOf[tuple[int, np.ndarray]],
    free_slots: int,
    max_distractors: int,
    rng: np.random.Generator,
) -> DistractorSet | None:
    """Draw one donor uniformly and up to ``min(max_distractors, free_slots)`` of its objects.

    Args:
        prepared: all recordings. candidates: :func:`donor_candidates` for the scene.
        free_slots (int): object slots left after the scene's own objects.
        max_distractors (int): the cap (0 disables distractors).
        rng (np.random.Generator): the only source of randomness.

    Returns:
        DistractorSet | None: None when nothing can be added.
    """
    limit = min(max_distractors, free_slots)
    if limit <= 0 or not candidates:
        return None
    donor, addable = candidates[int(rng.integers(len(candidates)))]
    if addable.size > limit:
        addable = rng.choice(addable, size=limit, replace=False)
    return DistractorSet.take(prepared[donor], addable)
