"""Assembling a synthetic recording: stage, task script, body, arms, objects, noise.

The steps, each vectorised over the T frames: draw the stage (table somewhere in the world, the
subject in front of it) and run the task script (objects and both hands' timelines); move the
trunk from the hands' activity; evaluate the holder's timeline, solve its arm, and move the objects
it carries rigidly with the hand; then the other hand, whose carried phases follow the objects the
first hand moved. Objects nobody holds at a frame are copies of one marker array, so they stay
bitwise still.
"""

from __future__ import annotations

import numpy as np

from ...skeleton import KIT_MMM_MARKERS, Skeleton
from ..sequence import ObjectMesh, Sequence
from ..vocab import KIT_OBJECT_LOOKUP_ORDER
from .body import TRUNK_MARKERS, Body, BodyMotion
from .config import SyntheticConfig
from .geometry import Pose, rot_z
from .ik import arm_markers, finger_angles, hand_frame_from_fingers, solve_arm
from .noise import add_dropout, add_noise, tremor
from .scene import Rand, Stage, TaskScene
from .tasks import TASK_SCRIPTS, TASKS

__all__ = ["generate_sequence"]

_TABLE_HEIGHT = 880.0  # kitchen_sideboard, 140 × 60 × 88 cm (data_formats.md A.6)
_TABLE_DEPTH = 600.0


def generate_sequence(task: str, seed: int, config: SyntheticConfig | None = None,
                      subject: int | None = None, *, take: int | None = None) -> Sequence:  # fmt: skip
    """One synthetic recording of ``task``.

    Args:
        task (str): one of :data:`TASKS`.
        seed (int): non-negative seed; the same (task, seed, config, subject) gives the same
            recording, bit for bit.
        config (SyntheticConfig | None): frame rate, noise, randomisation; defaults if None.
        subject (int | None): the subject (fixes the body); drawn from the seed if None.
        take (int | None): take number for the name and metadata (default: the seed).

    Returns:
        A :class:`Sequence` named ``"<task>/subject_<s>/take_<k>"`` with the KIT MMM markers in mm,
        finger angles, object markers, annotated per-hand contact and actions.
    """
    cfg = config if config is not None else SyntheticConfig()
    if task not in TASK_SCRIPTS:
        raise ValueError(f"task: unknown synthetic task {task!r}; expected one of {TASKS}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed: expected a non-negative int, got {seed!r}")
    rng = np.random.default_rng([int(seed), TASKS.index(task), 0x5E9])
    subject = int(rng.integers(8)) if subject is None else subject
    body = Body.for_subject(subject)
    rand = Rand(rng, cfg.timing_spread, cfg.amplitude_spread, cfg.placement_spread)
    stage, motion_draws = _stage(body, rng, rand, cfg.frame_rate)
    holder = 1 if rand.coin(cfg.swap_hands) else 0
    scene = TASK_SCRIPTS[task](stage, holder, float(rng.uniform(*cfg.duration)))
    T = int(np.ceil(scene.duration * cfg.frame_rate))
    times = np.arange(T) / cfg.frame_rate

    motion = _body_motion(body, stage, scene, times, motion_draws)
    trunk, shoulders = motion.place(body)
    heading = rot_z(np.array(motion.yaw))
    rest = [_rest_pose(body, shoulders[:, s], heading, s) for s in (0, 1)]

    human = np.empty((T, len(KIT_MMM_MARKERS), 3))
    index = {m: i for i, m in enumerate(KIT_MMM_MARKERS)}
    human[:, [index[m] for m in TRUNK_MARKERS]] = trunk
    initial = [pose for _, pose in scene.objects]
    moved: dict[int, Pose] = {}
    markers: dict[int, np.ndarray] = {}
    held_any = np.zeros((T, len(scene.objects)), dtype=bool)
    contact = np.full((T, 2), -1, dtype=np.int64)
    actions = np.empty((T, 2), dtype=object)
    fingers = np.empty((T, 2, 19))
    for side in scene.order:
        plan = scene.plans[side]
        carry = None
        if plan.carry_source is not None:
            src = plan.carry_source
            carry = moved.get(src, initial[src].repeat(T)) @ initial[src].inv()
        res = plan.evaluate(rest[side], carry, task)
        # No tremor of its own while a hand follows an object the other hand moves (RollOut's left).
        own = np.ones(T, dtype=bool) if plan.obj < 0 else ~res.held | (scene.carrier[plan.obj] == side)
        target = res.pose.p + cfg.tremor_mm * tremor(rng, times) * own[:, None]
        swivel = _swivel(rng, rand, times, res.main, cfg.frame_rate)
        hint = heading @ np.array([0.3 * (2.0 * side - 1.0), -1.0, -1.0])  # elbow back, down, a bit out
        elbow, wrist, bend, axis = solve_arm(shoulders[:, side], target, body.upper_arm, body.forearm,
                                             hint, swivel, side)  # fmt: skip
        hand = Pose(res.pose.R, wrist)
        arm = arm_markers(body.hand, body.height, side, shoulders[:, side], elbow, wrist, bend, axis, hand.R)
        prefix = "LR"[side]
        for j, m in enumerate(("UPA", "AEL", "AOL", "FRA", "HPS", "HTS", "IFD", "WPS", "WTS")):
            human[:, index[prefix + m]] = arm[:, j]
        for obj, carrier in scene.carrier.items():
            if carrier == side:
                moved[obj], markers[obj] = _attach(scene.objects[obj][0].markers, initial[obj], hand, res.held)
        if plan.obj >= 0:
            held_any[:, plan.obj] |= res.held
            contact[:, side] = np.where(res.held, plan.obj, -1)
        actions[:, side] = res.labels
        closure = scene.objects[plan.obj][0].spec.closure if plan.obj >= 0 else 0.0
        fingers[:, side] = finger_angles(res.grasp, closure, rng.normal(0.0, 0.03, 19))

    objects = np.empty((T, len(scene.objects), 4, 3))
    for i, (model, pose) in enumerate(scene.objects):
        objects[:, i] = markers[i] if i in markers else np.broadcast_to(pose.apply(model.markers), (T, 4, 3))
    human, objects = add_noise(rng, human, objects, held_any, cfg.noise_mm, cfg.noise_still_objects)
    human = add_dropout(rng, human, cfg.dropout, cfg.dropout_gap)
    return _assemble(task, int(seed), subject, seed if take is None else take, cfg, body, stage, scene,
                     times, human, fingers, objects, contact, actions)  # fmt: skip


def _stage(body: Body, rng: np.random.Generator, rand: Rand, rate: float) -> tuple[Stage, dict]:
    """Table root somewhere in the world (floor level), the subject standing at its front edge."""
    H = body.height
    table = np.array([rng.uniform(-2000.0, 2000.0), rng.uniform(-2000.0, 2000.0), 0.0])
    front = table[1] - _TABLE_DEPTH / 2
    root = np.array([table[0] + rand.place(-150.0, 150.0), front - 0.10 * H - rand.place(20.0, 60.0), 0.0])
    lean = np.deg2rad(8.0 + 20.0 * (H - 1500.0) / 450.0) + rand.place(-0.05, 0.05)
    draws = {"root": root, "yaw": rand.place(-0.08, 0.08), "lean": lean,
             "phases": rng.uniform(0, 2 * np.pi, 6), "freqs": rng.uniform(0.08, 0.3, 6),
             "amps": rng.uniform(0.4, 1.0, 6)}  # fmt: skip
    still = BodyMotion(root, draws["yaw"], np.array([lean]), np.zeros(1), np.zeros(1), np.zeros(1),
                       np.zeros((1, 3)))  # fmt: skip
    shoulders = still.place(body)[1][0]
    return Stage(body, table, _TABLE_HEIGHT, front, float(root[0]), shoulders, rate, rand), draws


def _activity(scene: TaskScene, T: int, rate: float) -> np.ndarray:
    """How busy each hand is, 0 … 1, smoothed over 0.8 s, (T, 2)."""
    busy = np.zeros((T, 2))
    for side, plan in enumerate(scene.plans):
        for seg in plan.segments:
            if seg.label != "Idle":
                busy[seg.k0 : min(seg.k1, T), side] = 1.0
    n = max(3, int(0.8 * rate) | 1)
    kernel = np.hanning(n + 2)[1:-1]
    kernel /= kernel.sum()
    pad = np.pad(busy, ((n // 2, n // 2), (0, 0)), mode="edge")
    return np.stack([np.convolve(pad[:, s], kernel, mode="valid") for s in (0, 1)], axis=1)


def _body_motion(body: Body, stage: Stage, scene: TaskScene, times: np.ndarray, d: dict) -> BodyMotion:
    """Lean, turn and sway of the trunk from what the hands do."""
    a = _activity(scene, len(times), stage.rate)
    heading = rot_z(np.array(d["yaw"]))
    turn = np.zeros(len(times))
    extra = np.zeros(len(times))
    for side, plan in enumerate(scene.plans):
        if plan.obj < 0:
            continue
        rel = heading.T @ (scene.objects[plan.obj][1].p - d["root"])
        turn += a[:, side] * np.arctan2(rel[0], max(rel[1], 100.0))
        far = np.linalg.norm(scene.objects[plan.obj][1].p - stage.shoulders[side]) / body.reach
        extra = np.maximum(extra, a[:, side] * np.clip((far - 0.6) / 0.4, 0.0, 1.0))
    turn = np.clip(0.35 * turn / np.maximum(a.sum(1), 1.0), -0.2, 0.2)
    w = [d["amps"][i] * np.sin(2 * np.pi * d["freqs"][i] * times + d["phases"][i]) for i in range(6)]
    sway = np.stack([6.0 * w[0], 5.0 * w[1], np.zeros_like(times)], -1)
    return BodyMotion(
        root=d["root"], yaw=float(d["yaw"]), pitch=d["lean"] + 0.08 * extra + 0.015 * w[2],
        turn=turn + 0.015 * w[3], roll=0.3 * turn + 0.01 * w[4],
        head_pitch=0.2 + 0.1 * a.max(1) + 0.05 * w[5], sway=sway,
    )  # fmt: skip


def _rest_pose(body: Body, shoulder: np.ndarray, heading: np.ndarray, side: int) -> Pose:
    """Relaxed hand beside the thigh, palm facing in, following the shoulder, (T,)."""
    sigma = 2.0 * side - 1.0
    H = body.height
    offset = heading @ np.array([sigma * 0.03 * H, 0.12 * H, -0.26 * H])
    R = hand_frame_from_fingers(heading @ np.array([-sigma, 0.0, 0.0]), heading @ np.array([0.0, 0.3, -1.0]))
    return Pose(np.broadcast_to(R, (len(shoulder), 3, 3)).copy(), shoulder + offset)


def _swivel(rng: np.random.Generator, rand: Rand, times: np.ndarray, main: np.ndarray, rate: float) -> np.ndarray:
    """Elbow swivel: a per-take bias, lifted during the main action, with slow wander."""
    n = max(3, int(0.8 * rate) | 1)
    kernel = np.hanning(n + 2)[1:-1]
    lift = np.convolve(np.pad(main.astype(float), n // 2, mode="edge"), kernel / kernel.sum(), mode="valid")
    return rand.amp(-0.1, 0.2) + 0.15 * lift + 0.05 * tremor(rng, times, slow=True)[:, 0]


def _attach(local: np.ndarray, start: Pose, hand: Pose, held: np.ndarray) -> tuple[Pose, np.ndarray]:
    """Rigid carrying: while held, the object keeps its pose in the hand frame from the grasp frame;
    otherwise it stays exactly where it was left. Returns poses (T,) and markers (T, 4, 3)."""
    T = len(held)
    R, p = np.empty((T, 3, 3)), np.empty((T, 3))
    out = np.empty((T, 4, 3))
    edges = np.flatnonzero(np.diff(np.concatenate([[0], held.astype(np.int8), [0]])))
    current, k = start, 0
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        R[k:a], p[k:a], out[k:a] = current.R, current.p, current.apply(local)
        carried = hand[a:b] @ (hand[a].inv() @ current)
        carried.R[0], carried.p[0] = current.R, current.p  # the grasp frame: not moved yet, exactly
        R[a:b], p[a:b], out[a:b] = carried.R, carried.p, carried.apply(local)
        out[a] = current.apply(local)
        current, k = carried[b - a - 1], b
    R[k:], p[k:], out[k:] = current.R, current.p, current.apply(local)
    return Pose(R, p), out


def _assemble(task, seed, subject, take, cfg, body, stage, scene, times, human, fingers, objects,
              contact, actions) -> Sequence:  # fmt: skip
    """Order the objects as KIT does, remap contacts, and build the Sequence."""
    classes = [m.cls for m, _ in scene.objects]
    order = sorted(range(len(classes)), key=lambda i: KIT_OBJECT_LOOKUP_ORDER.index(classes[i]))
    remap = np.empty(len(order) + 1, dtype=np.int64)
    remap[np.array(order)] = np.arange(len(order))
    remap[-1] = -1  # contact -1 indexes the last entry
    names = tuple(classes[i] for i in order)
    T = len(times)
    return Sequence(
        name=f"{task}/subject_{subject}/take_{take}",
        times=times,
        human=human,
        objects=objects[:, order],
        object_names=names,
        object_classes=names,
        contact=remap[contact],
        skeleton=Skeleton.kit_mmm(fingers=cfg.fingers),
        fingers=fingers if cfg.fingers else None,
        actions=actions.astype(str),
        object_meshes=tuple(_own_mesh(scene.objects[i][0].mesh) for i in order),
        object_extents=np.stack([scene.objects[i][0].extents for i in order]),
        table=np.broadcast_to(stage.table, (T, 3)).copy(),
        contact_source="annotation",
        meta={
            "task": task,
            "main_action": task,
            "subject": int(subject),
            "take": int(take),
            "subject_height_mm": round(float(body.height), 3),
            "generator": "synthetic",
            "seed": int(seed),
            "frame_rate": float(cfg.frame_rate),
            **scene.roles,
        },  # fmt: skip
    )


def _own_mesh(mesh: ObjectMesh) -> ObjectMesh:
    """A writable copy of a cached mesh, so a recording never shares arrays with the cache."""
    return ObjectMesh(mesh.vertices.copy(), mesh.faces.copy())
