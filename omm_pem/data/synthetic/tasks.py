"""The task scripts: nine bimanual kitchen tasks modelled on the KIT main actions (the bowl tasks
Stir, Mix and Scoop live in ``bowl_tasks.py``).

Each script places the task's objects (KIT classes of ``ACTION_OBJECTS``) on the table and
describes what the hands do. ``σ`` is +1 when the right hand uses the tool (as for the right-handed
KIT subjects) and −1 when the roles are swapped; placements mirror with it. Lengths are mm, times s.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .bowl_tasks import mix, scoop, stir
from .geometry import Pose, ramped_phase, rot_x, rotation_about, smoothstep, unit
from .scene import UP, Stage, TaskScene, at_tip, flat, holder_and_tool, tool_rotation, tool_yaw
from .timeline import HandPlan

__all__ = ["TASKS", "TASK_SCRIPTS"]

_DOWN = -UP


def cut(st: Stage, holder: int, duration: float) -> TaskScene:
    """One hand steadies the cucumber on the board; the other slices it with the knife."""
    r, sigma = st.rand, 1.0 - 2.0 * holder
    bx, bd = sigma * r.place(-40, 40), 75 + r.place(10, 60)
    board = st.put("cutting_board_small", bx, bd, np.pi / 2 + r.place(-0.12, 0.12))
    cuc = st.put("cucumber_cut", bx + sigma * r.place(-30, 10), bd + r.place(-15, 15),
                 -sigma * np.pi / 2 + r.place(-0.15, 0.15), on=board[0].extents[1])  # fmt: skip
    knife = st.put("knife_black", bx + sigma * (310 + r.place(0, 50)), r.place(50, 110),
                   tool_yaw(sigma, st), flip=sigma < 0)  # fmt: skip
    (cm, c0), (km, k0) = cuc, knife
    axis = c0.R @ np.array([0.0, 1.0, 0.0])  # towards the free end
    heading = unit(np.array([-sigma * r.amp(0.1, 0.35), 1.0, 0.0]))
    R_use = tool_rotation(k0.R, (1, 0, 0), (0, 0, 1), _DOWN, heading, r.amp(0.05, 0.2))
    board_top = board[1].p[2] + board[0].extents[1] / 2
    lift, period, slice_, saw = r.amp(15, 35), r.amp(0.45, 0.8), r.amp(5, 12), r.amp(5, 20)
    s0 = r.amp(70, 100)

    def action(suggested: float):
        main = min(suggested, period * (s0 + 40) / slice_ + 0.5)

        def path(t, d):
            ph = ramped_phase(t, d, period, min(0.4, d / 4))
            tip = c0.p + (s0 - slice_ * ph / (2 * np.pi))[:, None] * axis
            tip[:, 2] = board_top + (cm.extents[0] + lift) * (0.5 + 0.5 * np.cos(ph))
            return at_tip(km, R_use, tip + saw * np.sin(ph)[:, None] * heading)

        return path, main

    return holder_and_tool(st, "Cut", cuc, knife, [board], action, holder, duration)


def pour(st: Stage, holder: int, duration: float) -> TaskScene:
    """One hand holds the cup; the other lifts the bottle beside it and pours into it."""
    r, sigma = st.rand, 1.0 - 2.0 * holder
    bottle_name = r.choice(("apple_juice", "milk_small"))
    cup_name = r.choice(("cup_small", "cup_large"))
    spare = r.choice([n for n in ("apple_juice", "milk_small", "cup_small", "cup_large")
                      if n not in (bottle_name, cup_name)])  # fmt: skip
    cup = st.put(cup_name, -sigma * r.place(0, 60), r.place(90, 150), r.place(-np.pi, np.pi))
    bottle = st.put(bottle_name, sigma * r.place(180, 260), r.place(70, 160), r.place(-np.pi, np.pi))
    extra = st.put(spare, sigma * r.place(-150, 50), r.place(320, 420), r.place(-np.pi, np.pi))
    (cm, c0), (bm, b0) = cup, bottle
    side = flat(b0.p - c0.p)
    cup_top = c0.p + UP * cm.extents[1] / 2
    beside = c0.p + side * (cm.extents[0] / 2 + bm.extents[0] / 2 + 25)
    beside[2] = cup_top[2] + 15 + bm.extents[1] / 2
    mouth0 = beside + b0.R @ bm.tip
    mouth1 = cup_top + side * r.amp(15, 35) + UP * r.amp(25, 60)
    tilt_axis = unit(np.cross(UP, -side))
    top, ramp, wobble = r.amp(1.4, 1.9), r.amp(0.8, 1.2), r.amp(0.8, 1.5)

    def action(suggested: float):
        def path(t, d):
            k = smoothstep(t / ramp) * (1.0 - smoothstep((t - d + ramp) / ramp))
            R = rotation_about(tilt_axis, top * k + 0.06 * np.sin(2 * np.pi * t / wobble) * k) @ b0.R
            return at_tip(bm, R, mouth0 + k[:, None] * (mouth1 - mouth0))

        return path, float(np.clip(suggested, 2.5, 6.0))

    return holder_and_tool(st, "Pour", cup, bottle, [extra], action, holder, duration)


def wipe(st: Stage, holder: int, duration: float) -> TaskScene:
    """One hand lifts the plate and tilts it; the other wipes it with the sponge in circles."""
    r, sigma = st.rand, 1.0 - 2.0 * holder
    plate = st.put("plate_dish", -sigma * r.place(20, 70), 138 + r.place(0, 20), r.place(-np.pi, np.pi))
    sponge = st.put("sponge_small", sigma * (260 + r.place(0, 60)), r.place(40, 120), r.place(-np.pi, np.pi))
    extras = [st.put("draining_rack", sigma * r.place(-100, 100), 450 + r.place(0, 8), r.place(-0.1, 0.1))]
    if r.coin(0.5):
        extras.append(st.put("cutting_board_small", -sigma * (300 + r.place(0, 40)), r.place(150, 165),
                             r.place(-0.1, 0.1)))  # fmt: skip
    (_, p0), (sm, s0) = plate, sponge
    tilt = rotation_about(np.array([0.0, 1.0, 0.0]), sigma * r.amp(0.0, 0.25)) @ rot_x(r.amp(0.25, 0.55))
    lift = Pose(tilt @ p0.R, p0.p + np.array([sigma * r.amp(0, 60), -r.amp(20, 60), r.amp(100, 170)]))
    surface = p0.p + UP * 2.0  # the plate's inner face, 2 mm above its box centre
    R0 = rotation_about(UP, r.place(-0.5, 0.5)) @ s0.R
    rad, ecc, period = r.amp(25, 70), r.amp(0.5, 1.0), r.amp(0.7, 1.3)
    turn = 1.0 if r.coin(0.5) else -1.0

    def action(suggested: float):
        def path(t, d):
            ph = turn * ramped_phase(t, d, period, 0.5)
            tip = surface + rad * np.stack([np.cos(ph), ecc * np.sin(ph), np.zeros_like(ph)], -1)
            return at_tip(sm, rotation_about(UP, 0.2 * np.sin(ph)) @ R0, tip)

        return path, suggested

    return holder_and_tool(st, "Wipe", plate, sponge, extras, action, holder, duration, lift=lift)


def peel(st: Stage, holder: int, duration: float) -> TaskScene:
    """One hand lifts the cucumber off the board and holds it; the other strokes it with the peeler."""
    r, sigma = st.rand, 1.0 - 2.0 * holder
    bx, bd = -sigma * r.place(0, 60), 75 + r.place(10, 50)
    board = st.put("cutting_board_small", bx, bd, np.pi / 2 + r.place(-0.12, 0.12))
    cuc = st.put("cucumber_peel", bx + r.place(-20, 20), bd + r.place(-15, 15),
                 sigma * np.pi / 2 + r.place(-0.15, 0.15), on=board[0].extents[1])  # fmt: skip
    peeler = st.put("peeler", sigma * (260 + r.place(0, 50)), r.place(40, 100), tool_yaw(sigma, st))
    bowl = st.put("mixing_bowl_green", sigma * r.place(0, 120), r.place(370, 440), r.place(-np.pi, np.pi))
    (cm, c0), (pm, q0) = cuc, peeler
    axis = c0.R @ np.array([0.0, 0.0, 1.0])  # towards the free end
    turn = rotation_about(UP, sigma * r.amp(0.5, 0.9))
    swung = turn @ axis
    Q = rotation_about(unit(np.cross(UP, swung)), r.amp(0.2, 0.4)) @ turn
    lift = Pose(Q @ c0.R, c0.p + np.array([sigma * r.amp(20, 60), r.amp(0, 40), r.amp(90, 150)]))
    R_use = tool_rotation(q0.R, (1, 0, 0), (0, 1, 0), UP, -sigma * np.array([1.0, 0.0, 0.0]), r.amp(0.4, 0.6))
    mid, amp, period = r.amp(20, 40), r.amp(50, 80), r.amp(0.8, 1.4)

    def action(suggested: float):
        def path(t, d):
            ph = ramped_phase(t, d, period, 0.4)
            tip = c0.p + (mid - amp * np.cos(ph))[:, None] * axis
            tip = tip + UP * (cm.extents[0] / 2 + 20 * np.maximum(0.0, -np.sin(ph)))[:, None]
            return at_tip(pm, R_use, tip)

        return path, suggested

    return holder_and_tool(st, "Peel", cuc, peeler, [board, bowl], action, holder, duration, lift=lift)


def transfer(st: Stage, holder: int, duration: float) -> TaskScene:
    """One hand tilts the cutting board over the bowl; the other scrapes it off with the knife."""
    r, sigma = st.rand, 1.0 - 2.0 * holder
    board = st.put("cutting_board_small", -sigma * r.place(60, 110), 75 + r.place(10, 40),
                   np.pi / 2 + r.place(-0.1, 0.1))  # fmt: skip
    bowl = st.put("mixing_bowl_green", sigma * r.place(180, 220), r.place(300, 340), r.place(-np.pi, np.pi))
    knife = st.put("knife_black", sigma * r.place(260, 320), r.place(25, 45), tool_yaw(sigma, st),
                   flip=sigma < 0)  # fmt: skip
    (bm, b0), (wm, w0), (km, k0) = board, bowl, knife
    end_local = np.array([0.0, 0.0, sigma * bm.extents[2] / 2])
    direction = flat(w0.p - b0.p)
    yaw = np.arctan2(np.cross(flat(b0.R @ end_local), direction)[2], np.dot(flat(b0.R @ end_local), direction))
    Q = rotation_about(unit(np.cross(UP, direction)), r.amp(0.15, 0.3)) @ rotation_about(UP, yaw)
    end_target = w0.p - direction * r.amp(30, 60)
    end_target[2] = w0.p[2] + wm.extents[1] / 2 + r.amp(0, 15)
    lift = Pose(Q @ b0.R, end_target - Q @ b0.R @ end_local)
    along = unit(b0.R @ end_local)
    top = b0.p + UP * bm.extents[1] / 2
    blade = sigma * unit(np.cross(UP, along))  # the blade lies across the board
    R_use = rotation_about(blade, -sigma * r.amp(0.4, 0.6)) @ tool_rotation(
        k0.R, (1, 0, 0), (0, 0, 1), _DOWN, blade, 0.1
    )
    s0, s1, period = r.amp(-60, 0), r.amp(100, 135), r.amp(0.9, 1.5)

    def action(suggested: float):
        def path(t, d):
            ph = ramped_phase(t, d, period, 0.4)
            s = s0 + (s1 - s0) * (0.5 - 0.5 * np.cos(ph))
            tip = top + s[:, None] * along + UP * (25 * np.maximum(0.0, -np.sin(ph)))[:, None]
            return at_tip(km, R_use, tip)

        return path, float(np.clip(suggested, 2.5, 8.0))

    return holder_and_tool(st, "Transfer", board, knife, [bowl], action, holder, duration, lift=lift)


def roll_out(st: Stage, holder: int, duration: float) -> TaskScene:
    """Both hands roll the rolling pin back and forth; the right hand leads (it moves the pin)."""
    r = st.rand
    pin = st.put("rolling_pin", r.place(-30, 30), r.place(120, 170), r.place(-0.1, 0.1))
    pm, p0 = pin
    lead, follow = HandPlan(1, st.rate, obj=0), HandPlan(0, st.rate, obj=0)
    follow.carry_source = 0
    g_lead, g_follow = st.grasp(pm, p0, 1, grip=1), st.grasp(pm, p0, 0, grip=0)
    off_lead = g_lead.inv() @ p0
    lead.idle(r.dur(0.3, 1.0))
    lead.to("Approach", r.dur(0.8, 1.2), g_lead)
    follow.idle(max(0.2, lead.t - r.dur(0.3, 0.9)))
    follow.to("Approach", max(lead.t + 0.1 - follow.t, r.dur(0.8, 1.2)), g_follow, carried=True)
    lead.stay("Hold", follow.t + r.dur(0.2, 0.5) - lead.t)
    follow.stay("Hold", lead.t - follow.t, carried=True)
    reach, period = r.amp(80, 140), r.amp(1.0, 1.8)
    main = max(2.0, duration - lead.t - 2.5)
    heading = np.array([r.amp(-0.15, 0.15), 1.0, 0.0])

    def path(t, d):
        ph = ramped_phase(t, d, period, 0.5)
        shift = (reach * (0.5 - 0.5 * np.cos(ph)))[:, None] * unit(heading)
        return Pose(np.broadcast_to(p0.R, (len(t), 3, 3)), p0.p + shift) @ off_lead.inv()

    lead.path("RollOut", main, path)
    follow.stay("RollOut", main, carried=True)
    follow.stay("Hold", r.dur(0.1, 0.4), carried=True)
    follow.to("Retreat", r.dur(0.7, 1.1), None)
    lead.stay("Hold", follow.t - 0.6 - lead.t + r.dur(0.0, 0.4))
    lead.to("Retreat", r.dur(0.7, 1.1), None)
    end = max(lead.t, follow.t) + r.dur(0.4, 1.0)
    for p in (lead, follow):
        p.finish()
    return TaskScene([pin], (follow, lead), {0: 1}, (1, 0), end, {"holder": "both", "tool": "both"})


#: The task scripts by KIT main action.
TASK_SCRIPTS: dict[str, Callable[[Stage, int, float], TaskScene]] = {
    "Cut": cut, "Pour": pour, "Stir": stir, "Wipe": wipe, "Peel": peel, "Transfer": transfer,
    "RollOut": roll_out, "Scoop": scoop, "Mix": mix,
}  # fmt: skip

#: The modelled tasks, named after the KIT main actions.
TASKS: tuple[str, ...] = tuple(TASK_SCRIPTS)
