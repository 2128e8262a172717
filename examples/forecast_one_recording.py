"""Forecast one recording from a start time: poses, objects, the OMM's α and the PEM's contacts.

The input is one recording file, a Sequence ``.npz`` or an MMM 2.0 ``.xml`` as in the KIT
Bimanual Manipulation dataset, and a trained checkpoint. Without ``--recording`` the script writes
a synthetic one as MMM XML (the KIT format), and without ``--checkpoint`` it trains a small model
first, so that it runs as it is. ``omm_pem.forecast.forecast_recording`` cuts the window that
starts at ``--start`` seconds, masks the ``--side`` arm, runs the model in evaluation mode and writes
``forecast.npz`` and ``forecast.json`` (table-centred millimetres, and the recording's frame as
``*_world``). The same is ``omm-pem forecast CHECKPOINT --recording FILE --start S --out PATH``.

Run it: ``python examples/forecast_one_recording.py`` (a few minutes on a CPU, most of it training),
``python examples/forecast_one_recording.py --checkpoint runs/quick/ours/best.pt --recording
my_take.xml --start 2.5`` for your own files, or with ``--tiny`` (seconds; what the tests run).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from omm_pem import preset
from omm_pem.config import apply_overrides
from omm_pem.data import generate_sequence, write_mmm
from omm_pem.forecast import forecast_recording
from omm_pem.train import train

#: The model trained when no checkpoint is given: the quick preset's widths, two tasks, six epochs.
DEFAULT = ["data.tasks=[Pour, Stir]", "train.epochs=6"]
TINY = ["data.tasks=[Pour]", "data.window.stride_s=1.0", "train.epochs=1"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", help="a trained checkpoint or run folder (default: train a small one)")
    parser.add_argument("--recording", help="a Sequence .npz or MMM .xml (default: write a synthetic one)")
    parser.add_argument("--start", type=float, default=1.0, help="seconds to the window's first observed frame")
    parser.add_argument("--side", choices=("left", "right"), default="right", help="the arm to mask")
    parser.add_argument("--out", default="runs/forecast_one_recording", help="output folder (default: %(default)s)")
    parser.add_argument("--tiny", action="store_true", help="tiny sizes: seconds (for tests)")
    args = parser.parse_args(argv)
    out = Path(args.out)
    if args.tiny:
        torch.set_num_threads(1)

    recording = args.recording
    if recording is None:  # a take the model never trained on (another seed), in the KIT layout
        seq = generate_sequence("Pour", seed=1234, subject=0, take=2)
        recording = write_mmm(seq, out / "recording" / "Pour" / "files_motions_0" / "Pour_02.xml")
        print(f"wrote {recording} ({seq.num_frames} frames, objects {', '.join(seq.object_names)})")
    checkpoint = args.checkpoint
    if checkpoint is None:
        config = apply_overrides(preset("tiny" if args.tiny else "quick"), (TINY if args.tiny else DEFAULT)
                                 + [f"train.out_dir={out / 'model'}"])  # fmt: skip
        checkpoint = train(config, resume=(out / "model" / "last.pt").exists(), progress=not args.tiny).best_checkpoint
        print(f"trained {checkpoint}")

    paths = forecast_recording(checkpoint, recording, args.start, args.side, out / "forecast")
    with np.load(paths["npz"]) as f:
        T1, real = int(f["observed_steps"]), f["object_mask"][0]
        names = f["object_names"][0][real]
        print(f"window: {f['human'].shape[1]} frames ({T1} observed), {args.side} arm masked, start {args.start} s")
        print(f"human {f['human'].shape} and objects {f['objects'].shape} in mm; alpha {f['alpha'].shape}, "
              f"contact {f['contact'].shape}")  # fmt: skip
        print("time s | contact left | contact right | " + " | ".join(f"alpha {n}" for n in names))
        for t in range(T1, f["human"].shape[1]):  # the forecast frames
            alpha = " | ".join(f"{a:.0f}" for a in f["alpha"][0, t][real])
            left, right = f["contact_name"][0, t]
            print(f"{f['times'][t]:+.1f} | {left} | {right} | {alpha}")
    print(f"wrote {paths['npz']} and {paths['json']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
