"""The same modules in both configurations: forecasting from a unimanual or a bimanual observation.

The paper's setting is *unimanual*: one arm of the subject is masked (zeroed, the objects it
handles frozen), so the model first reconstructs the bimanual past (stage 1, eqs. 1–8) and then
forecasts from its reconstruction (stage 2, eqs. 9–17). With ``model.bimanual_input=true`` the
same OMM and PEM run in a model without the reconstruction stage, which forecasts from the true
bimanual past. This script trains both on the same synthetic windows (same data, same seed), then
evaluates them on the same validation windows and prints one table.

Reading the table: the bimanual model has no reconstruction, so its −1:0 cells are empty, and its
0:2 and 0:2* cells are equal (both forecast from the true past). Compare the unimanual model's 0:2
(from what it reconstructed) with its 0:2* (from the true past, as the bimanual model always is):
the gap is the cost of seeing one arm only.

Run it: ``python examples/unimanual_vs_bimanual.py`` (a few minutes on a CPU), or with ``--tiny``
(seconds; what the tests run).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from omm_pem import load_checkpoint, preset, write_results
from omm_pem.config import apply_overrides
from omm_pem.data import build_datasets, make_loader
from omm_pem.evaluate import evaluate
from omm_pem.pipeline import results_table
from omm_pem.train import train

#: A few minutes of one CPU core: the quick preset's widths, three tasks, six epochs per model.
DEFAULT = ["data.tasks=[Cut, Pour, Stir]", "train.epochs=6"]
#: Seconds: the tiny preset on two tasks, a window every second, one epoch.
TINY = ["data.tasks=[Cut, Pour]", "data.window.stride_s=1.0", "train.epochs=1"]
#: Row name -> the switch that makes it.
CONFIGURATIONS = {"unimanual": "model.bimanual_input=false", "bimanual": "model.bimanual_input=true"}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="runs/unimanual_vs_bimanual", help="output folder (default: %(default)s)")
    parser.add_argument("--tiny", action="store_true", help="tiny sizes: seconds (for tests)")
    args = parser.parse_args(argv)
    out = Path(args.out)
    if any((out / row / "last.pt").exists() for row in CONFIGURATIONS):
        parser.error(f"--out: {out} already holds a run; choose another folder")
    if args.tiny:
        torch.set_num_threads(1)
    base = apply_overrides(preset("tiny" if args.tiny else "quick"), TINY if args.tiny else DEFAULT)

    # train both: the data and the training seeds are the config's, so both see the same windows
    models = {}
    for row, switch in CONFIGURATIONS.items():
        config = apply_overrides(base, [switch, f"train.out_dir={out / row}"])
        result = train(config, progress=not args.tiny)
        models[row], config, _ = load_checkpoint(result.best_checkpoint)
        print(f"{row}: {sum(p.numel() for p in models[row].parameters()):,} parameters, "
              f"{len(result.history)} epochs, last validation loss {result.history[-1]['val/total']:.3g}")  # fmt: skip

    # evaluate both on the same validation windows, each window once per masked arm
    val = build_datasets(config).val
    results = evaluate(models, make_loader(val, config.eval.batch_size), rows=tuple(CONFIGURATIONS),
                       skeleton=val.prepared[0].skeleton, units=config.eval.units)  # fmt: skip
    written = write_results(results, out, config={"rows": dict(CONFIGURATIONS)})
    print(results_table(written["markdown"]))
    gap = {c: results.rows["unimanual"][c]["overall"] for c in ("0:2", "0:2*")}
    print(f"unimanual overall error: {gap['0:2']:.1f} mm from its reconstruction, {gap['0:2*']:.1f} mm from the "
          f"true past; bimanual: {results.rows['bimanual']['0:2']['overall']:.1f} mm")  # fmt: skip
    print(f"wrote {', '.join(str(p) for p in written.values())}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
