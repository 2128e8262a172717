"""Animated GIFs of one window: ground truth beside one or more predictions, with the contact bars of Fig. 3.

Each GIF frame is one time step of the window: the T1 observed frames first (a prediction panel
shows the reconstruction of the bimanual past, eqs. 1–8), then the T2 forecast frames (eqs. 9–17),
so a GIF of a window has exactly T1 + T2 frames. Every 3-D panel draws the skeleton's bones
(``Skeleton.bones``) with the masked arm highlighted and each real object's markers, joined in an
outline, in a colour of its own. Below them, as in the paper's Fig. 3, one bar per hand and source
(the truth, then each model) shows the object in contact at every step, in the object's colour or
grey for "no contact"; white marks a step that was not classified (the observed hand during
reconstruction, or a model without the PEM). A vertical line follows the current step.

:func:`render_gif` draws one model (ground truth | prediction); :func:`render_comparison_gif` draws
several models on the same window (ground truth | model A | model B ...), e.g. the reference model
beside its "w/o OMM + PEM" ablation, so that drifting objects and floating hands show side by side.

Speed: one figure is built once and its artists are updated per frame, so 30 frames render in a few
seconds on a laptop CPU. matplotlib and Pillow are imported inside the rendering functions.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

from .data.batch import Batch
from .forecast import NOT_CLASSIFIED, _atomic_bytes, predicted_contact
from .model.output import ForecastOutput
from .skeleton import Skeleton

__all__ = ["render_gif", "render_comparison_gif", "window_tracks", "NO_CONTACT_COLOUR"]

#: Colour of "no contact" in the contact bars.
NO_CONTACT_COLOUR = (0.75, 0.75, 0.75)
_ARM_COLOUR = "tab:red"
_BODY_COLOUR = "0.25"
_OBJECT_COLOURS = (0, 1, 2, 4, 5, 6, 8, 9)  # tab10 without red (the masked arm) and grey (no contact)
_PANEL_WIDTH_IN = 4.0


def _numpy(t: torch.Tensor | None) -> np.ndarray | None:
    return None if t is None else t.detach().to("cpu", torch.float64).numpy()


def window_tracks(batch: Batch, output: ForecastOutput, index: int = 0) -> dict[str, np.ndarray]:
    """The arrays a GIF draws, in table-centred millimetres, over all T = T1 + T2 frames.

    Args:
        batch (Batch): the windows (model units).
        output (ForecastOutput): the model's output for ``batch``.
        index (int): which window.

    Returns:
        dict: ``true_human``/``pred_human`` (T, J, D), ``true_objects``/``pred_objects``
        (T, n, K, D) for the n real objects, ``true_contact``/``pred_contact`` (T, 2) with the
        object's index among the real ones, -1 for none and :data:`~omm_pem.forecast.NOT_CLASSIFIED` (pred only),
        ``side`` (), ``real`` (n,) slot indices.

    Shape:
        see Returns.
    """
    if not 0 <= index < batch.batch_size:
        raise ValueError(f"index: expected a window in [0, {batch.batch_size}), got {index}")
    T1, T2, N = batch.observed_steps, batch.future_steps, batch.num_objects
    if output.forecast.human.shape[1] != T2:
        raise ValueError(f"output: forecast has {output.forecast.human.shape[1]} frames, batch has T2 = {T2}")
    mm = batch.unit_mm
    real = np.flatnonzero(batch.object_mask[index].cpu().numpy())
    rec = output.reconstruction
    past_h = batch.observed_human if rec is None else rec.human  # bimanual input: nothing reconstructed
    past_x = batch.observed_objects if rec is None else rec.objects
    pred_h = np.concatenate([_numpy(past_h[index]), _numpy(output.forecast.human[index])]) * mm
    pred_x = np.concatenate([_numpy(past_x[index]), _numpy(output.forecast.objects[index])]) * mm
    true_c = batch.contact[index].cpu().numpy()
    slot_to_real = np.full(N + 1, -1, dtype=np.int64)  # slot -> position among real objects
    slot_to_real[real] = np.arange(real.size)
    pred_c = predicted_contact(output, T1, N)[index]
    pred_c = np.where(pred_c >= 0, slot_to_real[pred_c.clip(0)], pred_c)
    return {
        "true_human": _numpy(batch.human[index]) * mm,
        "pred_human": pred_h,
        "true_objects": _numpy(batch.objects[index])[:, real] * mm,
        "pred_objects": pred_x[:, real],
        "true_contact": slot_to_real[true_c],
        "pred_contact": pred_c,
        "side": np.int64(int(batch.side[index])),
        "real": real,
    }


def _bone_groups(skeleton: Skeleton, side: int) -> tuple[np.ndarray, np.ndarray]:
    """Bones (E, 2) of the masked arm and of the rest of the body."""
    bones = skeleton.bone_index if skeleton.bones else np.zeros((0, 2), np.int64)
    arm = np.isin(bones, skeleton.arm_index[side].numpy()).any(axis=1)
    return bones[arm], bones[~arm]


def _limits(points: np.ndarray, margin: float = 0.1) -> np.ndarray:
    """(D, 2) axis limits around the finite points of (..., D), with equal spans."""
    flat = points.reshape(-1, points.shape[-1])
    flat = flat[np.isfinite(flat).all(axis=1)]
    low, high = flat.min(axis=0), flat.max(axis=0)
    centre, half = (low + high) / 2, max(float((high - low).max()) / 2, 1.0) * (1 + margin)
    return np.stack([centre - half, centre + half], axis=1)


def _contact_image(contacts: list[np.ndarray], colours: np.ndarray) -> np.ndarray:
    """(2 S, T, 3) RGB rows of S sources' (T, 2) contacts: the left hand's S rows, then the right's."""
    palette = np.vstack([colours, [NO_CONTACT_COLOUR, (1.0, 1.0, 1.0)]])  # objects, none, not classified
    rows = np.stack([c[:, hand] for hand in (0, 1) for c in contacts])  # (2 S, T)
    n = len(colours)
    return palette[np.select([rows >= 0, rows == NOT_CLASSIFIED], [rows, n + 1], n)]


def _skeleton_for(batch: Batch, skeleton: Skeleton | None) -> Skeleton:
    J, D = batch.human.shape[-2:]
    if skeleton is None:  # the preset with this many joints: KIT MMM (53) or bimacs (15)
        presets = {53: Skeleton.kit_mmm, 15: lambda: Skeleton.bimacs(dims=D)}
        if J not in presets:
            raise ValueError(f"skeleton: required for a body of {J} joints (presets: KIT MMM 53, bimacs 15)")
        skeleton = presets[J]()
    if skeleton.num_joints != J:
        raise ValueError(f"skeleton: {skeleton.name!r} has {skeleton.num_joints} joints, the batch {J}")
    return skeleton


def render_gif(
    batch: Batch,
    output: ForecastOutput,
    path: str | os.PathLike,
    index: int = 0,
    fps: int = 5,
    skeleton: Skeleton | None = None,
    object_names: list[str] | None = None,
    title: str | None = None,
    dpi: int = 72,
) -> Path:
    """Write an animated GIF of window ``index``: ground truth (left) and prediction (right).

    Args:
        batch (Batch): the windows, in model units (``unit_mm`` converts to mm).
        output (ForecastOutput): the model's output for ``batch`` (e.g. :func:`omm_pem.forecast.forecast`'s
            model call, in evaluation mode).
        path (str | PathLike): the ``.gif`` to write, atomically (temporary file, then rename).
        index (int): which window of the batch.
        fps (int): frames per second of the animation.
        skeleton (Skeleton | None): gives the bones and arms; by default the KIT MMM body when
            J = 53 and the bimacs body when J = 15.
        object_names (list[str] | None): legend names of the real objects; from
            ``batch.meta[index]["object_names"]`` when omitted.
        title (str | None): a line above the panels.
        dpi (int): resolution of the frames.

    Returns:
        Path: ``path``; the GIF holds exactly T1 + T2 frames.

    Shape:
        batch fields as in :class:`~omm_pem.data.batch.Batch`; ``output.forecast`` has T2 frames.
    """
    return render_comparison_gif(batch, {"prediction": output}, path, index=index, fps=fps, skeleton=skeleton,
                                 object_names=object_names, title=title, dpi=dpi)  # fmt: skip


def render_comparison_gif(
    batch: Batch,
    outputs: Mapping[str, ForecastOutput],
    path: str | os.PathLike,
    index: int = 0,
    fps: int = 5,
    skeleton: Skeleton | None = None,
    object_names: list[str] | None = None,
    title: str | None = None,
    dpi: int = 72,
) -> Path:
    """Write one GIF of window ``index`` with the ground truth and every model's prediction side by side.

    The panels are, from the left: the ground truth, then one per entry of ``outputs`` in its
    order, all on the same axes. The contact bars hold, per hand, the true object and each model's
    predicted one.

    Args:
        batch (Batch): the windows, in model units.
        outputs (Mapping[str, ForecastOutput]): panel label -> that model's output for ``batch``,
            e.g. ``{"omm-pem (OMM + PEM)": ours, "w/o OMM + PEM": ablation}``.
        path (str | PathLike): the ``.gif`` to write, atomically.
        index (int): which window of the batch.
        fps (int): frames per second of the animation.
        skeleton (Skeleton | None): bones and arms; by default from J as in :func:`render_gif`.
        object_names (list[str] | None): legend names of the real objects (default: the window's).
        title (str | None): a line above the panels.
        dpi (int): resolution of the frames.

    Returns:
        Path: ``path``; the GIF holds exactly T1 + T2 frames of 1 + len(outputs) panels.

    Raises:
        ValueError: no outputs, an output of another window length, a bad ``index``, ``fps`` or
            ``skeleton``.

    Shape:
        batch fields as in :class:`~omm_pem.data.batch.Batch`; every ``output.forecast`` has T2 frames.
    """
    if fps < 1:
        raise ValueError(f"fps: expected a positive integer, got {fps!r}")
    if not outputs:
        raise ValueError("outputs: expected at least one label -> ForecastOutput, got none")
    skeleton = _skeleton_for(batch, skeleton)
    tracks = {label: window_tracks(batch, out, index) for label, out in outputs.items()}
    first = next(iter(tracks.values()))
    panels = [("ground truth", first["true_human"], first["true_objects"])]
    panels += [(label, t["pred_human"], t["pred_objects"]) for label, t in tracks.items()]
    contacts = [("true", first["true_contact"])] + [(label, t["pred_contact"]) for label, t in tracks.items()]
    n = first["real"].size
    if object_names is None:
        meta = batch.meta[index] if index < len(batch.meta) else {}
        object_names = list(meta.get("object_names", []))[:n]
    object_names = list(object_names) + [f"object {i}" for i in range(len(object_names), n)]
    frames = _animate(panels, contacts, batch.observed_steps, skeleton, int(first["side"]), object_names,
                      title or "", dpi)  # fmt: skip
    return _save_gif(frames, Path(path), fps)


def _animate(panels: list, contacts: list, T1: int, skeleton: Skeleton, side: int, object_names: list[str],
             title: str, dpi: int) -> list:  # fmt: skip
    """Palette images of every frame: the 3-D (or 2-D) panels above, the contact bars below."""
    import matplotlib
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch
    from PIL import Image

    T, J, D = panels[0][1].shape
    n, P = len(object_names), len(panels)
    cmap = matplotlib.colormaps["tab10"]
    colours = np.array([cmap(_OBJECT_COLOURS[i % 8])[:3] for i in range(n)]).reshape(n, 3)
    arm_bones, body_bones = _bone_groups(skeleton, side)
    limits = _limits(np.concatenate([panels[0][1].reshape(T, -1, D), panels[0][2].reshape(T, -1, D)], axis=1))

    rows = 2 * len(contacts)
    # layout in inches: title, panels, gap, one bar row per hand and source, axis label and legend
    W, H = _PANEL_WIDTH_IN * P, 0.6 + 3.4 + 0.4 + 0.16 * rows + 0.75
    fig = Figure(figsize=(W, H), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    grid = fig.add_gridspec(1, P, left=0.02, right=0.98, top=1 - 0.6 / H, bottom=1 - 4.0 / H, wspace=0.02)
    fig.suptitle(title, fontsize=10, y=1 - 0.05 / H, va="top")
    artists = []
    for col, (label, human, objects) in enumerate(panels):
        if D == 3:
            from mpl_toolkits.mplot3d.art3d import Line3DCollection

            ax = fig.add_subplot(grid[col], projection="3d")
            ax.set_zlim(*limits[2])
            ax.set_box_aspect((1, 1, 1))
            ax.view_init(elev=25, azim=-60)
            lines = Line3DCollection
        else:
            ax = fig.add_subplot(grid[col])
            ax.set_aspect("equal")
            ax.invert_yaxis()  # image keypoints: y grows downwards
            lines = LineCollection
        ax.set_xlim(*limits[0])
        ax.set_ylim(*limits[1])
        ax.tick_params(labelsize=6)
        body = lines([], colors=_BODY_COLOUR, linewidths=1.2)
        arm = lines([], colors=_ARM_COLOUR, linewidths=2.2)
        ax.add_collection(body)
        ax.add_collection(arm)
        (joints,) = ax.plot(*([[]] * D), linestyle="", marker="o", markersize=1.5, color=_BODY_COLOUR)
        markers = [ax.plot(*([[]] * D), linestyle="-", linewidth=1.5, marker="o", markersize=3.5,
                           color=colours[i])[0] for i in range(n)]  # fmt: skip
        artists.append((label, human, objects, ax, body, arm, joints, markers))

    bars = fig.add_axes((1.5 / W, 0.75 / H, 1 - 1.5 / W - 0.02, 0.16 * rows / H))  # labels need 1.5 in
    bars.imshow(_contact_image([c for _, c in contacts], colours), aspect="auto", interpolation="nearest",
                extent=(-0.5, T - 0.5, rows - 0.5, -0.5))  # fmt: skip
    names = [f"{hand} {label}" for hand in ("left", "right") for label, _ in contacts]
    bars.set_yticks(range(rows), names, fontsize=6)
    bars.axhline(len(contacts) - 0.5, color="black", linewidth=0.8)  # between the hands
    bars.set_xticks([0, T1 - 1, T - 1], [f"{1 - T1}", "0", f"+{T - T1}"], fontsize=6)
    bars.set_xlabel("frame (0 = last observed)", fontsize=6)
    bars.axvline(T1 - 0.5, color="black", linewidth=0.8)
    cursor = bars.axvline(0, color="black", linewidth=2.0)
    legend = [Patch(color=colours[i], label=object_names[i]) for i in range(n)]
    legend += [Patch(color=NO_CONTACT_COLOUR, label="no contact"), Patch(color=_ARM_COLOUR, label="masked arm")]
    bars.legend(handles=legend, fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.35 / (0.16 * rows)),
                ncol=min(len(legend), 6 + 2 * (P - 2)), frameon=False)  # fmt: skip

    images = []
    for t in range(T):
        stage = "observed (reconstruction)" if t < T1 else "forecast"
        for label, human, objects, ax, body, arm, joints, markers in artists:
            pose = human[t]  # (J, D)
            body.set_segments(pose[body_bones])
            arm.set_segments(pose[arm_bones])
            joints.set_data_3d(*pose.T) if D == 3 else joints.set_data(*pose.T)
            for i, line in enumerate(markers):
                points = objects[t, i]  # (K, D)
                points = np.concatenate([points, points[:1]])  # a closed outline through the markers
                line.set_data_3d(*points.T) if D == 3 else line.set_data(*points.T)
            ax.set_title(f"{label}\n{stage}, frame {t - T1 + 1:+d}", fontsize=8)
        cursor.set_xdata([t, t])
        canvas.draw()
        rgb = Image.fromarray(np.asarray(canvas.buffer_rgba())[..., :3])
        # one palette for all frames, from the first: colours stay put and distinct (orange is not red)
        palette = images[0] if images else rgb.quantize(colors=255, method=Image.Quantize.MEDIANCUT)
        images.append(rgb.quantize(palette=palette, dither=Image.Dither.NONE))
    return images


def _save_gif(images: list, path: Path, fps: int) -> Path:
    """Write the frames as a looping GIF, atomically (every frame differs: the cursor moves)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    _atomic_bytes(path, lambda handle: images[0].save(
        handle, format="GIF", save_all=True, append_images=images[1:], duration=round(1000 / fps),
        loop=0, optimize=False, disposal=1,
    ))  # fmt: skip
    return path
