"""Per-hand timelines: phases with labels, contact, and the hand poses they aim at.

A :class:`HandPlan` is a list of segments on the frame grid, each with a fine-action label (or the
task's main action), whether the hand holds its object, and how the hand target moves:

- ``rest``: the relaxed pose beside the hip, which follows the shoulder;
- ``to``: a minimum-jerk blend from wherever the previous segment ended to a target pose;
- ``stay``: keep the previous segment's end pose;
- ``path``: a function of time (the periodic part of a main action).

A segment may be *carried*: its poses are given in the frame of another object at its initial
pose and move with that object (the tool hand stirs inside the bowl the other hand holds, wherever
that hand moves the bowl). Segment boundaries lie on frames, so the end pose of one segment is
evaluated at the first frame of the next and the hand target never jumps.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..vocab import NO_CONTACT_ACTIONS
from .geometry import Pose, smoothstep

__all__ = ["HandPlan", "PlanResult"]

PathFn = Callable[[np.ndarray, float], Pose]


@dataclass(frozen=True)
class _Segment:
    label: str
    k0: int
    k1: int  # exclusive; a huge number for the final rest
    kind: str
    held: bool
    carried: bool
    target: Pose | None = None
    path: PathFn | None = None


@dataclass(frozen=True)
class PlanResult:
    """A plan evaluated on the frame grid.

    Attributes:
        pose (Pose): hand targets (wrist position and hand rotation), (T,).
        labels (np.ndarray): (T,) str action labels.
        held (np.ndarray): (T,) bool, the hand holds its object.
        grasp (np.ndarray): (T,) finger closing 0 … 1.
        main (np.ndarray): (T,) bool, the main action runs.
    """

    pose: Pose
    labels: np.ndarray
    held: np.ndarray
    grasp: np.ndarray
    main: np.ndarray


class HandPlan:
    """The timeline of one hand, built phase by phase.

    Args:
        side (int): 0 left, 1 right.
        frame_rate (float): frames per second; durations are rounded to whole frames.
        obj (int): index of the one object this hand touches, -1 for none.
    """

    def __init__(self, side: int, frame_rate: float, obj: int = -1) -> None:
        self.side = side
        self.rate = frame_rate
        self.obj = obj
        self.carry_source: int | None = None
        self.segments: list[_Segment] = []
        self.k = 0

    @property
    def t(self) -> float:
        """Current end of the plan, seconds."""
        return self.k / self.rate

    def _add(self, label: str, duration: float, kind: str, **kw) -> _Segment:
        n = max(1, int(round(duration * self.rate)))
        held = kw.pop("held", label not in NO_CONTACT_ACTIONS)
        if held and self.obj < 0:
            raise ValueError(f"plan: segment {label!r} holds an object but the hand has none")
        seg = _Segment(label, self.k, self.k + n, kind, held, kw.pop("carried", False), **kw)
        self.segments.append(seg)
        self.k += n
        return seg

    def idle(self, until: float) -> None:
        """Rest until time ``until`` (at least one frame)."""
        self._add("Idle", until - self.t, "rest", held=False)

    def to(self, label: str, duration: float, target: Pose | None, carried: bool = False, **kw) -> None:
        """Blend to ``target`` (a single hand pose; None: the rest pose) over ``duration`` s."""
        self._add(label, duration, "to", target=target, carried=carried, **kw)

    def stay(self, label: str, duration: float, carried: bool = False, **kw) -> None:
        """Keep the previous end pose for ``duration`` seconds."""
        self._add(label, duration, "stay", carried=carried, **kw)

    def path(self, label: str, duration: float, fn: PathFn, carried: bool = False, **kw) -> None:
        """Follow ``fn(t, duration) -> Pose`` (t in seconds since the segment start)."""
        self._add(label, duration, "path", path=fn, carried=carried, **kw)

    def finish(self) -> None:
        """Rest from the current end to the end of the recording."""
        self.segments.append(_Segment("Idle", self.k, 1 << 40, "rest", False, False))

    def evaluate(self, rest: Pose, carry: Pose | None, main_label: str) -> PlanResult:
        """Hand targets on the frame grid.

        Args:
            rest (Pose): the rest pose at every frame, (T,).
            carry (Pose | None): motion of the carrying object relative to its initial pose
                (T,); needed when a segment is carried.
            main_label (str): the task's main action label.
        """
        T = len(rest)
        R = np.empty((T, 3, 3))
        p = np.empty((T, 3))
        labels = np.empty(T, dtype=object)
        held = np.zeros(T, dtype=bool)
        grasp = np.zeros(T)
        end: Pose | None = None  # world pose at the first frame after the previous segment
        for seg in self.segments:
            k0, k1 = seg.k0, min(seg.k1, T)
            if k0 >= T:
                break
            ks = np.arange(k0, min(seg.k1, T - 1) + 1)  # this segment's frames, plus the next one
            tt = (ks - k0) / self.rate
            if seg.kind == "rest":
                world = rest[ks]
            else:
                if end is None:
                    raise ValueError(f"plan: segment {seg.label!r} cannot start the timeline")
                move = carry[ks] if seg.carried else None
                start = carry[k0].inv() @ end if seg.carried else end
                if seg.kind == "to":
                    s = smoothstep(tt / ((seg.k1 - k0) / self.rate))
                    target = seg.target if seg.target is not None else rest[min(seg.k1, T - 1)]
                    local = start.interpolate(target, s)
                elif seg.kind == "stay":
                    local = start.repeat(len(ks))
                else:
                    local = seg.path(tt, (seg.k1 - k0) / self.rate)
                world = move @ local if move is not None else local
            n = k1 - k0
            R[k0:k1], p[k0:k1] = world.R[:n], world.p[:n]
            end = world[len(ks) - 1]
            labels[k0:k1] = seg.label
            held[k0:k1] = seg.held
            frac = tt[:n] / max((seg.k1 - k0) / self.rate, 1e-9)
            if seg.label == "Approach":
                grasp[k0:k1] = smoothstep((frac - 0.55) / 0.45)
            elif seg.label == "Retreat":
                grasp[k0:k1] = 1.0 - smoothstep(frac / 0.45)
            elif seg.held:
                grasp[k0:k1] = 1.0
        labels = labels.astype(str)
        return PlanResult(Pose(R, p), labels, held, grasp, labels == main_label)
