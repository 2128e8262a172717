"""Small hand-made recordings for the data-pipeline tests.

Each recording has the KIT MMM body drifting slowly, the objects of one KIT task (markers on a
small square around each object's centre), the left hand holding object 0 and the right hand object
1 during fixed intervals (the held object moves; every other object stays bit-for-bit still), a
table that may wobble, and finger angles. Sampling may be irregular so that resampling matters.
"""

from __future__ import annotations

import numpy as np

from omm_pem.data.sequence import Sequence
from omm_pem.data.vocab import ACTION_OBJECTS
from omm_pem.skeleton import Skeleton

__all__ = ["make_sequence", "make_dataset_sequences", "HOLD_LEFT", "HOLD_RIGHT"]

#: Seconds during which the left hand holds object 0 and the right hand object 1.
HOLD_LEFT = (1.0, 2.6)
HOLD_RIGHT = (2.0, 3.7)

_MARKER_OFFSETS = np.array([[30.0, 0, 0], [-30.0, 0, 0], [0, 30.0, 0], [0, 0, 30.0]])


def _held_path(times: np.ndarray, start: np.ndarray, hold: tuple[float, float], rng) -> np.ndarray:
    """Centre of an object that is still, moves while held, then stays where it was put down."""
    direction = rng.normal(size=3) * 80.0
    phase = np.clip((times - hold[0]) / (hold[1] - hold[0]), 0.0, 1.0)
    path = start + np.sin(phase * np.pi / 2)[:, None] ** 2 * direction
    path[times <= hold[0]] = start  # exactly still before the pick-up
    path[times >= hold[1]] = path[np.argmax(times >= hold[1])]  # exactly still after release
    return path


def make_sequence(
    name: str = "Cut/subject_1/take_0",
    task: str = "Cut",
    duration: float = 5.0,
    raw_rate: float = 100.0,
    seed: int = 0,
    irregular: bool = False,
    table_wobble: float = 0.0,
    num_objects: int | None = None,
    fingers: bool = True,
    holds: bool = True,
) -> Sequence:
    """A recording of ``task`` lasting ``duration`` seconds (see the module docstring)."""
    rng = np.random.default_rng(seed)
    skeleton = Skeleton.kit_mmm(fingers=fingers)
    count = int(round(duration * raw_rate)) + 1
    times = np.linspace(0.0, duration, count)
    if irregular:
        inner = times[1:-1] + rng.uniform(-0.3, 0.3, count - 2) / raw_rate
        times = np.concatenate([[0.0], np.sort(inner), [duration]])
    T = times.shape[0]
    table = np.array([400.0, 300.0, 900.0]) + table_wobble * np.sin(times * 3.0)[:, None]
    body = rng.normal(size=(53, 3)) * 200.0 + np.array([400.0, -200.0, 1000.0])
    human = body + np.sin(times)[:, None, None] * rng.normal(size=(1, 53, 3)) * 20.0
    classes = ACTION_OBJECTS[task][: num_objects or len(ACTION_OBJECTS[task])]
    n = len(classes)
    centres = np.repeat(rng.uniform(-300, 300, size=(1, n, 3)), T, axis=0)
    centres[..., 2] = 900.0 + 10.0  # on the table top
    contact = -np.ones((T, 2), dtype=np.int64)
    for hand, (obj, hold) in enumerate(((0, HOLD_LEFT), (1, HOLD_RIGHT))):
        if holds and obj < n:
            centres[:, obj] = _held_path(times, centres[0, obj], hold, rng)
            contact[(times >= hold[0]) & (times < hold[1]), hand] = obj
    objects = centres[:, :, None, :] + _MARKER_OFFSETS  # (T, n, 4, 3)
    finger = None
    if fingers:
        finger = np.sin(times[:, None, None] + rng.uniform(0, 3, size=(1, 2, 19)))
    return Sequence(
        name=name,
        times=times,
        human=human,
        objects=objects,
        object_names=classes,
        object_classes=classes,
        contact=contact,
        skeleton=skeleton,
        fingers=finger,
        object_extents=np.full((n, 3), 60.0),
        table=table,
        meta={"main_action": task},
    )


def make_dataset_sequences(seed: int = 0, **kwargs) -> list[Sequence]:
    """Recordings of four tasks (Cut, Pour, RollOut, Mix), so that every task has a donor."""
    tasks = ("Cut", "Pour", "RollOut", "Mix")
    return [
        make_sequence(name=f"{task}/take_{seed}", task=task, seed=seed + k, **kwargs)
        for k, task in enumerate(tasks)
    ]
