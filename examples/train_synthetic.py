"""Train the reference model on a synthetic dataset, evaluate it and print the paper's table.

A template for a training script of your own, in four steps:

1. write a dataset to a folder (here: synthetic recordings as ``Sequence`` ``.npz`` files, the one
   form every loader produces);
2. describe the run with an ``ExperimentConfig``: a preset plus ``key=value`` overrides, the same
   keys as ``omm-pem --set`` and the YAML files;
3. train (Adam on the paper's loss; ``config.yaml``, ``best.pt``, ``last.pt``, ``metrics.csv``);
4. evaluate the best checkpoint with the paper's protocol (each validation window once per masked
   arm; columns −1:0, 0:2, 0:2*) and write ``results.json``, ``results.md``, ``results.csv``.

For your copy of KIT MoCap, skip step 1 and set ``data.source=kit_mocap`` and
``data.root=/path/to/kit_mocap`` (``docs/data_kit_mocap.md``).

Run it: ``python examples/train_synthetic.py`` (about two minutes on a CPU: the quick preset's
widths on three tasks, eight epochs), or with ``--tiny`` (seconds; what the tests run).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from omm_pem import load_checkpoint, preset, write_results
from omm_pem.config import apply_overrides
from omm_pem.data import build_datasets, generate_dataset, make_loader
from omm_pem.data.synthetic import TASKS
from omm_pem.evaluate import evaluate
from omm_pem.pipeline import results_table
from omm_pem.train import train

#: About two minutes of one CPU core: the quick preset's widths, three tasks, eight epochs.
DEFAULT = ["data.tasks=[Cut, Pour, Stir]", "train.epochs=8"]
#: Seconds: the tiny preset (widths of 16, 4 + 4 frames) on two tasks, a window every second.
TINY = ["data.tasks=[Cut, Pour]", "data.window.stride_s=1.0", "train.epochs=1"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="runs/train_synthetic", help="output folder (default: %(default)s)")
    parser.add_argument("--tiny", action="store_true", help="tiny sizes: seconds (for tests)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="one more config override, e.g. --set train.epochs=4 (repeatable)")  # fmt: skip
    args = parser.parse_args(argv)
    out = Path(args.out)
    if (out / "ours" / "last.pt").exists():
        parser.error(f"--out: {out} already holds a run; choose another folder")
    if args.tiny:
        torch.set_num_threads(1)

    # 1. the dataset: every (task, subject, take) recording, saved as a Sequence .npz
    base = apply_overrides(preset("tiny" if args.tiny else "quick"), (TINY if args.tiny else DEFAULT) + args.set)
    d = base.data
    recordings = generate_dataset(tasks=d.tasks or TASKS, subjects=d.subjects, takes=d.takes, seed=d.seed)
    for seq in recordings:
        seq.save(out / "data" / f"{seq.name.replace('/', '_')}.npz")  # "Cut_subject_0_take_2.npz": take 2
    print(f"wrote {len(recordings)} recordings to {out / 'data'}")

    # 2. the run: read that folder (takes 0-1 train, take 2 validates) and train into <out>/ours
    config = apply_overrides(base, ["data.source=npz", f"data.root={out / 'data'}", f"train.out_dir={out / 'ours'}"])
    result = train(config, progress=not args.tiny)
    print(f"trained {len(result.history)} epochs; best checkpoint {result.best_checkpoint}")

    # 3. evaluate the best weights; "w/ GT" runs them with the ground-truth motion and contact labels
    model, config, _ = load_checkpoint(result.best_checkpoint)
    val = build_datasets(config).val
    results = evaluate(model, make_loader(val, config.eval.batch_size), rows=("ours", "w/ GT"),
                       skeleton=val.prepared[0].skeleton, units=config.eval.units)  # fmt: skip

    # 4. the tables, as files and on the terminal
    written = write_results(results, out, config=config)
    print(results_table(written["markdown"]))
    print(f"wrote {', '.join(str(p) for p in written.values())}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
