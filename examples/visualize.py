"""Animated GIFs of one validation window: ground truth beside the prediction, with contact bars.

``omm_pem.viz.render_gif`` draws one model: the ground truth on the left, the prediction on the
right, one GIF frame per step (the T1 observed frames show the model's reconstruction of the
bimanual past, then come the T2 forecast frames), the masked arm in red, each object in its colour,
and below, as in the paper's Fig. 3, the true and the predicted object in contact per hand.
``omm_pem.viz.render_comparison_gif`` draws several models on the same window, one panel each.

Without ``--checkpoint`` the script trains the reference model and its "w/o OMM + PEM" ablation
briefly, so that it runs as it is; the window is the validation window whose masked hand holds an
object longest, as in the main job. It writes ``forecast.gif`` (the first model) and, when there is
a second model, ``forecast_compare.gif``. The same is ``omm-pem visualize CHECKPOINT --index I
--compare OTHER --out FILE.gif``.

Run it: ``python examples/visualize.py`` (a few minutes on a CPU, most of it training),
``python examples/visualize.py --checkpoint runs/quick/ours --compare runs/quick/ablation`` for the
main job's models, or with ``--tiny`` (seconds; what the tests run).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from omm_pem import load_checkpoint, preset
from omm_pem.cli_commands import model_label
from omm_pem.config import apply_overrides
from omm_pem.data import build_datasets, collate_windows
from omm_pem.pipeline import pick_window
from omm_pem.train import train
from omm_pem.viz import render_comparison_gif, render_gif

#: The models trained when no checkpoint is given: the quick preset's widths, two tasks, five epochs.
DEFAULT = ["data.tasks=[Cut, Pour]", "train.epochs=5"]
TINY = ["data.tasks=[Cut, Pour]", "data.window.stride_s=1.0", "train.epochs=1"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", help="a checkpoint or run folder (default: train ours and the ablation)")
    parser.add_argument("--compare", help="a second checkpoint to draw beside the first on the same window")
    parser.add_argument("--index", type=int, help="validation item (default: the longest-held object's window)")
    parser.add_argument("--out", default="runs/visualize", help="output folder (default: %(default)s)")
    parser.add_argument("--tiny", action="store_true", help="tiny sizes: seconds (for tests)")
    args = parser.parse_args(argv)
    out = Path(args.out)
    if args.tiny:
        torch.set_num_threads(1)

    if args.compare and not args.checkpoint:
        parser.error("--compare: give --checkpoint too")
    checkpoints = [path for path in (args.checkpoint, args.compare) if path]
    if not checkpoints:  # train both briefly, on the same windows
        base = apply_overrides(preset("tiny" if args.tiny else "quick"), TINY if args.tiny else DEFAULT)
        for modules, folder in (("omm+pem", "ours"), ("none", "ablation")):
            config = apply_overrides(base, [f"modules={modules}", f"train.out_dir={out / folder}"])
            resume = (out / folder / "last.pt").exists()
            checkpoints.append(train(config, resume=resume, progress=not args.tiny).best_checkpoint)
    models, config = {}, None
    for path in checkpoints:
        model, own, _ = load_checkpoint(path)  # in evaluation mode
        label = model_label(own)  # "omm-pem (OMM + PEM)", "w/o OMM + PEM", "CAHMP + OMM + PEM", ...
        models[label if label not in models else f"{label} ({path})"] = model
        config = config or own  # the first model's data gives the window

    # one validation window (each window appears twice: left arm masked, then right)
    val = build_datasets(config).val
    index = pick_window(val) if args.index is None else args.index
    batch = collate_windows([val[index]])
    meta = batch.meta[0]
    title = f"{meta['sequence']}, start {meta['start']:.1f} s, {meta['side']} arm masked"
    with torch.no_grad():
        outputs = {label: model(batch) for label, model in models.items()}
    skeleton = val.prepared[0].skeleton
    first = next(iter(outputs))
    path = render_gif(batch, outputs[first], out / "forecast.gif", skeleton=skeleton, title=f"{first}: {title}")
    print(f"wrote {path} ({batch.observed_steps + batch.future_steps} frames: "
          f"{batch.observed_steps} observed, {batch.future_steps} forecast)")  # fmt: skip
    if len(outputs) > 1:
        path = render_comparison_gif(batch, outputs, out / "forecast_compare.gif", skeleton=skeleton, title=title)
        print(f"wrote {path} (panels: ground truth, {', '.join(outputs)})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
