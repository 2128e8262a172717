"""Bowl tasks: one hand holds the mixing bowl; the other stirs, tosses or scoops in it.

Stir and Mix move the tool's head in loops inside the bowl; Scoop carries spoonfuls from the bowl
to a plate or cup beside it and tips them out. ``σ`` is +1 when the right hand holds the tool.
"""

from __future__ import annotations

import numpy as np

from .geometry import ramped_phase, rotation_about
from .objects import object_model
from .scene import UP, Stage, TaskScene, at_tip, flat, holder_and_tool, keyframe_path, tool_rotation, tool_yaw

__all__ = ["stir", "mix", "scoop"]


def _bowl_and_tool(st: Stage, sigma: float, tool_name: str, bowl_name: str = "mixing_bowl_green"):
    """The bowl just in front of the holding hand's side, the tool lying across beyond it."""
    r = st.rand
    bowl_model = object_model(bowl_name)
    radius = bowl_model.extents[0] / 2
    bowl = st.put(bowl_name, -sigma * r.place(0, 50), radius + r.place(0, 40), r.place(-np.pi, np.pi))
    half = object_model(tool_name).extents[0] / 2
    tool = st.put(tool_name, sigma * (radius + 20 + half + r.place(0, 30)), r.place(50, 110),
                  tool_yaw(sigma, st))  # fmt: skip
    return bowl, tool, radius


def _circling(st: Stage, bowl, tool, radius: float, sigma: float, task: str):
    """Stir-like action: the tool's head circles inside the bowl (Stir, Mix)."""
    r = st.rand
    (bm, b0), (tm, t0) = bowl, tool
    bottom = b0.p[2] - bm.extents[1] / 2 + 4
    heading0 = flat(b0.p - t0.p)
    rad = r.amp(0.2, 0.4) * radius
    depth, period, turn = r.amp(25, 50), r.amp(0.55, 1.1), 1.0 if r.coin(0.5) else -1.0
    pitch, start = r.amp(0.8, 1.05), 0.0 if sigma > 0 else np.pi
    toss = r.amp(20, 50) if task == "Mix" else 0.0

    def action(suggested: float):
        def path(t, d):
            ph = start + turn * ramped_phase(t, d, period, 0.5)
            if toss:  # mixing: the head dives and lifts along a stroke that slowly turns
                direction = heading0[None, :] * np.cos(ph)[:, None] + np.cross(UP, heading0) * 0.3
                tip = b0.p + rad * direction
                tip[:, 2] = bottom + depth + toss * (0.5 + 0.5 * np.sin(ph))
                R = tool_rotation(t0.R, (1, 0, 0), (0, 1, 0), UP, heading0, pitch - 0.25 + 0.25 * np.sin(ph))
            else:
                tip = b0.p + rad * np.stack([np.cos(ph), 0.8 * np.sin(ph), np.zeros_like(ph)], -1)
                tip[:, 2] = bottom + depth
                R = tool_rotation(t0.R, (1, 0, 0), (0, 1, 0), UP, heading0, pitch + 0.1 * np.sin(ph))
            return at_tip(tm, R, tip)

        return path, suggested

    return action


def stir(st: Stage, holder: int, duration: float) -> TaskScene:
    """One hand holds the bowl; the other stirs inside it with the whisk or the spoon."""
    r, sigma = st.rand, 1.0 - 2.0 * holder
    tool_name = r.choice(("egg_whisk", "tablespoon"))
    bowl, tool, radius = _bowl_and_tool(st, sigma, tool_name, r.choice(("mixing_bowl_green", "mixing_bowl_small")))
    extras = [st.put("cup_large", sigma * r.place(-100, 100), r.place(330, 420), r.place(-np.pi, np.pi))]
    action = _circling(st, bowl, tool, radius, sigma, "Stir")
    return holder_and_tool(st, "Stir", bowl, tool, extras, action, holder, duration)


def mix(st: Stage, holder: int, duration: float) -> TaskScene:
    """One hand holds the bowl; the other tosses the salad with the fork or the spoon."""
    r, sigma = st.rand, 1.0 - 2.0 * holder
    tool_name = r.choice(("salad_fork", "salad_spoon"))
    spare = "salad_spoon" if tool_name == "salad_fork" else "salad_fork"
    bowl, tool, radius = _bowl_and_tool(st, sigma, tool_name)
    half = object_model(spare).extents[0] / 2
    extras = [st.put(spare, -sigma * (radius + 20 + half + r.place(0, 30)), r.place(50, 110),
                     (0.0 if sigma > 0 else np.pi) + r.place(-0.3, 0.3))]  # fmt: skip
    action = _circling(st, bowl, tool, radius, sigma, "Mix")
    return holder_and_tool(st, "Mix", bowl, tool, extras, action, holder, duration)


def scoop(st: Stage, holder: int, duration: float) -> TaskScene:
    """One hand holds the bowl; the other scoops from it into a plate or cup with a spoon."""
    r, sigma = st.rand, 1.0 - 2.0 * holder
    bowl, tool, radius = _bowl_and_tool(st, sigma, r.choice(("ladle", "tablespoon", "salad_spoon")))
    target_name = r.choice(("plate_dish", "cup_large", "cup_small"))
    if target_name == "plate_dish":
        target = st.put(target_name, sigma * r.place(190, 230), r.place(340, 390), r.place(-np.pi, np.pi))
    else:
        target = st.put(target_name, sigma * r.place(150, 200), r.place(260, 320), r.place(-np.pi, np.pi))
    (bm, b0), (tm, t0), (gm, g0) = bowl, tool, target
    towards = flat(b0.p - t0.p)
    bottom = b0.p[2] - bm.extents[1] / 2 + 4
    rim = b0.p[2] + bm.extents[1] / 2
    dip = b0.p - towards * r.amp(10, 40)
    dip[2] = bottom + r.amp(25, 40)
    up_ = b0.p - towards * r.amp(40, 70)
    up_[2] = rim + r.amp(25, 45)
    over = g0.p + UP * (gm.extents[1] / 2 + r.amp(30, 50))
    R_dip = tool_rotation(t0.R, (1, 0, 0), (0, 1, 0), UP, towards, r.amp(0.8, 1.0))
    R_up = tool_rotation(t0.R, (1, 0, 0), (0, 1, 0), UP, flat(over - up_ + towards * 50), r.amp(0.3, 0.45))
    R_pour = rotation_about(R_up @ np.array([1.0, 0.0, 0.0]), sigma * r.amp(1.1, 1.5)) @ R_up
    keys = [at_tip(tm, R_dip, dip), at_tip(tm, R_up, up_), at_tip(tm, R_up, over),
            at_tip(tm, R_pour, over), at_tip(tm, R_up, over), at_tip(tm, R_up, up_)]  # fmt: skip
    steps = [r.amp(0.5, 0.8), r.amp(0.6, 0.9), r.amp(0.4, 0.6), r.amp(0.3, 0.5), r.amp(0.6, 0.9),
             r.amp(0.5, 0.8)]  # fmt: skip
    cycle = float(sum(steps))

    def action(suggested: float):
        n = int(np.clip(round(suggested / cycle), 1, 4))
        return keyframe_path(keys * n + keys[:1], steps * n), n * cycle

    return holder_and_tool(st, "Scoop", bowl, tool, [target], action, holder, duration)
