"""Building blocks of the task scripts: the stage, seeded randomisation, and the hold-and-use plan.

Most KIT kitchen tasks share one structure: one hand (the *holder*) takes an object and keeps it
steady, on the table or lifted, while the other hand (the *tool* hand) picks up a tool, works with
it on the held object, and puts it back. :func:`holder_and_tool` builds both hands' timelines for
that structure; each task only supplies the objects, where they stand, and the tool's motion
during the main action (expressed at the held object's initial pose, so it follows the holder).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .body import Body
from .geometry import Pose, rot_z, rotation_about, smoothstep, unit
from .objects import ObjectModel, grasp_pose, object_model, rest_height, rest_pose
from .timeline import HandPlan

__all__ = [
    "Stage", "Rand", "TaskScene", "holder_and_tool", "tool_rotation", "keyframe_path", "flat", "at_tip",
    "tool_yaw", "UP",
]  # fmt: skip

UP = np.array([0.0, 0.0, 1.0])
ToolPath = Callable[[np.ndarray, float], Pose]


class Rand:
    """Seeded draws whose spread the config scales (spread 0 gives the middle of every range)."""

    def __init__(self, rng: np.random.Generator, timing: float, amplitude: float, placement: float):
        self.rng, self._spread = rng, {"dur": timing, "amp": amplitude, "place": placement}

    def _draw(self, kind: str, lo: float, hi: float) -> float:
        mid = 0.5 * (lo + hi)
        return float(mid + self._spread[kind] * (self.rng.uniform(lo, hi) - mid))

    def dur(self, lo: float, hi: float) -> float:
        """A phase duration in seconds."""
        return self._draw("dur", lo, hi)

    def amp(self, lo: float, hi: float) -> float:
        """An amplitude, period, radius or angle of a motion."""
        return self._draw("amp", lo, hi)

    def place(self, lo: float, hi: float) -> float:
        """A placement offset (mm) or yaw (rad)."""
        return self._draw("place", lo, hi)

    def choice(self, options: tuple[str, ...] | list[str]) -> str:
        """One of ``options``."""
        return options[int(self.rng.integers(len(options)))]

    def coin(self, p: float) -> bool:
        """True with probability ``p``."""
        return bool(self.rng.random() < p)


@dataclass
class Stage:
    """Where things are: the table, the subject in front of it, the nominal shoulders.

    Attributes:
        body (Body): the subject.
        table (np.ndarray): table root (floor level, centre of the sideboard), (3,) world mm.
        top (float): world z of the table top; ``front`` the world y of its front edge.
        x0 (float): world x of the subject's body root.
        shoulders (np.ndarray): nominal shoulder joint centres (left, right), (2, 3).
        rate (float): frame rate; ``rand`` the seeded draws.
    """

    body: Body
    table: np.ndarray
    top: float
    front: float
    x0: float
    shoulders: np.ndarray
    rate: float
    rand: Rand

    def at(self, lateral: float, depth: float, height: float = 0.0) -> np.ndarray:
        """A world point ``lateral`` mm right of the subject, ``depth`` mm beyond the table's front
        edge and ``height`` mm above the table top."""
        return np.array([self.x0 + lateral, self.front + depth, self.top + height])

    def put(self, variant: str, lateral: float, depth: float, yaw: float, on: float = 0.0,
            flip: bool = False) -> tuple[ObjectModel, Pose]:  # fmt: skip
        """An object resting on the table (or on something ``on`` mm high) at a place and yaw."""
        model = object_model(variant)
        return model, rest_pose(model, self.at(lateral, depth, on + rest_height(model)), yaw, flip)

    def grasp(self, model: ObjectModel, pose: Pose, side: int, grip: int = 0) -> Pose:
        """The hand pose of ``side`` grasping ``model`` at ``pose``."""
        return grasp_pose(model, pose, side, self.shoulders[side], self.body.hand, grip)


@dataclass
class TaskScene:
    """A task script's output: objects at their initial poses and both hands' plans.

    Attributes:
        objects (list[tuple[ObjectModel, Pose]]): every object and its initial pose.
        plans (tuple[HandPlan, HandPlan]): left and right timelines.
        carrier (dict[int, int]): object index -> the side whose hand moves it.
        order (tuple[int, int]): sides in the order their arms must be solved.
        duration (float): length of the recording, s.
        roles (dict[str, str]): what each hand does, for the metadata.
    """

    objects: list[tuple[ObjectModel, Pose]]
    plans: tuple[HandPlan, HandPlan]
    carrier: dict[int, int]
    order: tuple[int, int]
    duration: float
    roles: dict[str, str] = field(default_factory=dict)


def flat(v: np.ndarray) -> np.ndarray:
    """The horizontal part of ``v``, normalised."""
    return unit(np.asarray(v, dtype=np.float64) * np.array([1.0, 1.0, 0.0]))


def at_tip(model: ObjectModel, R: np.ndarray, tip: np.ndarray) -> Pose:
    """The tool pose whose functional point lies at ``tip`` with orientation ``R`` (vectorised)."""
    tip = np.asarray(tip, dtype=np.float64)
    R = np.broadcast_to(R, tip.shape[:-1] + (3, 3))
    return Pose(R, tip - (R @ model.tip))


def tool_yaw(sigma: float, st: Stage) -> float:
    """Yaw of a tool lying across the table beside the tool hand, its head towards the middle."""
    return (np.pi if sigma > 0 else 0.0) + st.rand.place(-0.3, 0.3)


def tool_rotation(R0: np.ndarray, axis: np.ndarray, ref: np.ndarray, ref_to: np.ndarray,
                  heading: np.ndarray, pitch: np.ndarray | float) -> np.ndarray:  # fmt: skip
    """Orientation of a tool in use, from its orientation ``R0`` lying on the table.

    Rolls the tool about its long axis until its local direction ``ref`` points towards ``ref_to``,
    turns it about the vertical until the long axis points along ``heading`` (horizontal), then
    tips the head down by ``pitch``. Vectorised over ``heading`` (..., 3) and ``pitch`` (...).
    """
    a0 = R0 @ np.asarray(axis, dtype=np.float64)
    r0 = R0 @ np.asarray(ref, dtype=np.float64)
    r_perp = unit(r0 - np.dot(r0, a0) * a0)
    t_perp = unit(ref_to - np.dot(ref_to, a0) * a0)
    roll = rotation_about(a0, np.arctan2(np.dot(np.cross(r_perp, t_perp), a0), np.dot(r_perp, t_perp)))
    heading = unit(np.asarray(heading, dtype=np.float64) * np.array([1.0, 1.0, 0.0]))
    yaw = np.arctan2(a0[0] * heading[..., 1] - a0[1] * heading[..., 0], np.sum(a0[:2] * heading[..., :2], -1))
    tilt = rotation_about(unit(np.cross(UP, heading)), np.asarray(pitch, dtype=np.float64))
    return tilt @ rot_z(yaw) @ roll @ R0


def keyframe_path(poses: list[Pose], durations: list[float]) -> ToolPath:
    """A path through single poses, blending each to the next with minimum jerk."""
    ends = np.cumsum(durations)
    starts = ends - np.asarray(durations)

    def path(t: np.ndarray, duration: float) -> Pose:
        i = np.minimum(np.searchsorted(ends, t, side="right"), len(durations) - 1)
        s = smoothstep((t - starts[i]) / np.asarray(durations)[i])
        out = Pose.identity(len(t))
        for j in np.unique(i):
            m = i == j
            step = poses[j].interpolate(poses[j + 1], s[m])
            out.R[m], out.p[m] = step.R, step.p
        return out

    return path


def holder_and_tool(st: Stage, task: str, holder: tuple[ObjectModel, Pose], tool: tuple[ObjectModel, Pose],
                    extras: list[tuple[ObjectModel, Pose]], action: Callable[[float], tuple[ToolPath, float]],
                    holder_side: int, duration: float, lift: Pose | None = None) -> TaskScene:  # fmt: skip
    """Timelines for "one hand holds, the other works with a tool on the held object".

    Args:
        st (Stage): the stage.
        task (str): main action label of the tool hand while it works.
        holder (tuple): the held object and its initial pose (object index 0).
        tool (tuple): the tool and its initial pose (object index 1).
        extras (list): objects nobody touches.
        action (Callable): ``action(suggested_duration) -> (path, duration)``; ``path(t, D)`` is the
            tool pose during the main action at the holder's *initial* pose.
        holder_side (int): side of the holding hand; the tool hand is the other one.
        duration (float): the recording length to aim for, s.
        lift (Pose | None): where the holder lifts its object to (None: it stays on the table).
    """
    r, h, s = st.rand, holder_side, 1 - holder_side
    (hm, h0), (tm, t0) = holder, tool
    ph, ps = HandPlan(h, st.rate, obj=0), HandPlan(s, st.rate, obj=1)
    ps.carry_source = 0
    ph.idle(r.dur(0.3, 1.2))
    grasp_h = st.grasp(hm, h0, h)
    off_h = grasp_h.inv() @ h0  # object in the hand frame, fixed while held
    ph.to("Approach", r.dur(0.8, 1.3), grasp_h)
    if lift is not None:
        ph.to("Move", r.dur(0.9, 1.4), lift @ off_h.inv())
    ready = ph.t
    ps.idle(max(0.2, ready - r.dur(0.4, 1.2)))
    grasp_s = st.grasp(tm, t0, s)
    off_s = grasp_s.inv() @ t0
    ps.to("Approach", r.dur(0.8, 1.2), grasp_s)
    raised = Pose(t0.R, t0.p + UP * r.amp(60.0, 110.0))
    ps.to("Move", r.dur(0.5, 0.8), raised @ off_s.inv())
    carry_in, descend = r.dur(0.6, 1.0), r.dur(0.35, 0.55)
    if ps.t + carry_in + descend < ready + 0.2:
        ps.stay("Move", ready + 0.2 - ps.t - carry_in - descend)
    path, main = action(max(2.0, duration - ps.t - carry_in - descend - 4.3))
    first, last = path(np.zeros(1), main)[0], path(np.full(1, main), main)[0]
    hover = r.amp(30.0, 60.0)  # come in from above and leave upwards, clear of rims and walls
    ps.to("Move", carry_in, Pose(first.R, first.p + UP * hover) @ off_s.inv(), carried=True)
    ps.to("Move", descend, first @ off_s.inv(), carried=True)
    ps.path(task, main, lambda t, d: path(t, d) @ off_s.inv(), carried=True)
    done = ps.t
    ps.to("Move", r.dur(0.35, 0.55), Pose(last.R, last.p + UP * hover) @ off_s.inv(), carried=True)
    back = Pose(rot_z(np.array(r.place(-0.2, 0.2))) @ t0.R,
                t0.p + np.array([r.place(-25, 25), r.place(-25, 25), 0.0]))  # fmt: skip
    ps.to("Move", r.dur(0.7, 1.1), Pose(back.R, back.p + UP * r.amp(40.0, 80.0)) @ off_s.inv())
    ps.to("Place", r.dur(0.4, 0.7), back @ off_s.inv())
    ps.to("Retreat", r.dur(0.7, 1.1), None)
    ph.stay("Hold", max(done + r.dur(0.2, 0.9) - ph.t, 0.1))
    if lift is not None:
        down = Pose(rot_z(np.array(r.place(-0.15, 0.15))) @ h0.R,
                    h0.p + np.array([r.place(-20, 20), r.place(-20, 20), 0.0]))  # fmt: skip
        ph.to("Move", r.dur(0.8, 1.2), Pose(down.R, down.p + UP * r.amp(25.0, 45.0)) @ off_h.inv())
        ph.to("Place", r.dur(0.4, 0.7), down @ off_h.inv())
    ph.to("Retreat", r.dur(0.7, 1.1), None)
    end = max(ph.t, ps.t) + r.dur(0.4, 1.0)
    for p in (ph, ps):
        p.finish()
    plans = (ph, ps) if h == 0 else (ps, ph)
    roles = {"holder": ("left", "right")[h], "tool": ("left", "right")[s]}
    return TaskScene([holder, tool, *extras], plans, {0: h, 1: s}, (h, s), end, roles)
