"""Draw one frame of each synthetic task: body markers and bones, object meshes and markers.

Run from the repository root::

    python docs/scripts/synthetic_frames.py            # writes docs/img/synthetic_<task>.png
    python docs/scripts/synthetic_frames.py --out /tmp/frames --seed 3

The frame shown is 40 % into the task's main action, seen from behind the subject's right
shoulder; arm markers are blue (left) and red (right), object markers black triangles. Object
meshes are posed by fitting their model markers to the recorded markers (Kabsch), so what is
drawn is what the Sequence holds.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from omm_pem.data.synthetic import TASKS, generate_sequence
from omm_pem.data.synthetic.objects import VARIANTS, object_model

TABLE_SIZE = (1400.0, 600.0, 880.0)  # kitchen_sideboard, mm


def _fit(local: np.ndarray, world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation and translation that map ``local`` markers onto ``world`` markers."""
    lc, wc = local.mean(0), world.mean(0)
    U, _, Vt = np.linalg.svd((local - lc).T @ (world - wc))
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    return R, wc - R @ lc


def _model_markers(cls: str, extents: np.ndarray) -> np.ndarray:
    for v in VARIANTS:
        m = object_model(v)
        if m.cls == cls and np.allclose(m.extents, extents):
            return m.markers
    raise ValueError(f"no object model of class {cls!r} with extents {extents}")


def draw(task: str, seed: int, subject: int, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    seq = generate_sequence(task, seed, subject=subject)
    main = np.flatnonzero((seq.actions == task).any(1))
    k = int(main[int(0.4 * len(main))]) if len(main) else seq.num_frames // 2
    fig = plt.figure(figsize=(5.0, 5.0), dpi=100)
    ax = fig.add_subplot(projection="3d")
    origin = seq.table[k]
    human = seq.human[k] - origin
    arms = seq.skeleton.arm_index.numpy()
    side_of = {int(j): side for side in (0, 1) for j in arms[side]}
    colours_lr = ("tab:blue", "tab:red")
    for a, b in seq.skeleton.bone_index:
        side = side_of.get(int(b), side_of.get(int(a)))
        colour, width = ("0.35", 1.0) if side is None else (colours_lr[side], 1.8)
        ax.plot(*human[[a, b]].T, color=colour, lw=width)
    ax.scatter(*human.T, s=5, color="0.2", depthshade=False)
    for side in (0, 1):
        ax.scatter(*human[arms[side]].T, s=10, color=colours_lr[side], depthshade=False)
    colours = plt.get_cmap("tab10").colors
    for i, name in enumerate(seq.object_names):
        markers = seq.objects[k, i] - origin
        R, t = _fit(_model_markers(name, seq.object_extents[i]), markers)
        mesh = seq.object_meshes[i]
        tris = (mesh.vertices @ R.T + t)[mesh.faces]
        held = bool((seq.contact[k] == i).any())
        ax.add_collection3d(Poly3DCollection(tris, facecolor=colours[(i + 2) % 10], edgecolor="none",
                                             alpha=0.55 if held else 0.3))  # fmt: skip
        ax.scatter(*markers.T, s=9, color="k", marker="^", depthshade=False)
    half = 470.0
    centre = np.array([human[:, 0].mean(), -200.0, human[:, 2].max() + 40.0 - half])
    lo, hi = centre - half, centre + half
    w, d, h = TABLE_SIZE
    x0, x1 = max(-w / 2, lo[0]), min(w / 2, hi[0])  # the sideboard, cut to the view
    y0, y1 = max(-d / 2, lo[1]), min(d / 2, hi[1])
    top = np.array([[x0, y0, h], [x1, y0, h], [x1, y1, h], [x0, y1, h]])
    ax.add_collection3d(Poly3DCollection([top], facecolor="burlywood", alpha=0.3, edgecolor="0.5"))
    for setter, a, b in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), lo, hi, strict=True):
        setter(a, b)
    ax.set_box_aspect((1, 1, 1))
    ax.view_init(elev=22, azim=-30)
    ax.set_axis_off()
    labels = " | ".join(f"{s}: {seq.actions[k, j]}" for j, s in enumerate(("left", "right")))
    ax.set_title(f"{task}  (t = {seq.times[k]:.1f} s)\n{labels}", fontsize=9)
    fig.subplots_adjust(0, 0, 1, 0.93)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/img"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--subject", type=int, default=1)
    args = parser.parse_args()
    for task in TASKS:
        draw(task, args.seed, args.subject, args.out / f"synthetic_{task.lower()}.png")
        print(args.out / f"synthetic_{task.lower()}.png")


if __name__ == "__main__":
    main()
