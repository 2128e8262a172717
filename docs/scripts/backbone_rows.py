"""Train and evaluate the backbone rows of docs/results.json (issue 5), next to the main job's rows.

Each row is its own training with the main job's preset on the same synthetic data, plain
(``modules=none``) and with the OMM and the PEM retrofitted (``modules=omm+pem``). The runs go two
at a time, one torch thread each (the machine has two cores), the longest first::

    python docs/scripts/backbone_rows.py train --runs runs/backbones
    python docs/scripts/backbone_rows.py evaluate --runs runs/backbones --into runs/quick

``train`` writes one run folder per row and a ``row.json`` beside its checkpoints (the command, its
wall time and the load average when it started). ``evaluate`` evaluates each run on the validation
split, each adapted backbone also with the ground-truth motion and contact labels (the rows
``<backbone>+omm+pem w/ GT``), and merges the rows into ``<into>/results.json`` with a
``config.backbone_rows`` record; that file is then copied to ``docs/results.json`` and the page
regenerated (``make_results_page.py``). Every step is an ``omm-pem`` command, printed as it runs.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from pathlib import Path

#: (row, model_name, modules), the longest training first so that the two lanes end together.
ROWS = (
    ("mod+omm+pem", "mod", "omm+pem"),
    ("mod", "mod", "none"),
    ("mtgcn+omm+pem", "mtgcn", "omm+pem"),
    ("mtgcn", "mtgcn", "none"),
    ("cahmp+omm+pem", "cahmp", "omm+pem"),
    ("cahmp", "cahmp", "none"),
)
_ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _command(argv: list[str]) -> str:
    return "OMP_NUM_THREADS=1 " + shlex.join(argv)


def _run(argv: list[str], log: Path) -> float:
    """Run one ``omm-pem`` command with one thread, its output into ``log``; the wall time."""
    print(f"$ {_command(argv)}", flush=True)
    start = time.perf_counter()
    with log.open("w", encoding="utf-8") as handle:
        done = subprocess.run(argv, stdout=handle, stderr=subprocess.STDOUT, env={**os.environ, **_ONE_THREAD})
    if done.returncode != 0:
        raise SystemExit(f"{shlex.join(argv)} failed with exit status {done.returncode}; see {log}")
    return time.perf_counter() - start


def _train_one(runs: Path, preset: str, row: str, model_name: str, modules: str) -> None:
    out = runs / row.replace("+", "_")
    out.mkdir(parents=True, exist_ok=True)
    argv = ["omm-pem", "train", "--preset", preset, "--set", f"model_name={model_name}",
            "--set", f"modules={modules}", "--out", str(out)]  # fmt: skip
    load = [f"{x:.2f}" for x in os.getloadavg()]
    wall = _run(argv, out / "train.log")
    record = {"command": _command(argv).replace(str(out), "RUN"), "train_wall_s": round(wall),
              "torch_threads": 1, "load_average_at_start": load}  # fmt: skip
    (out / "row.json").write_text(json.dumps(record, indent=1) + "\n", encoding="utf-8")
    print(f"{row}: trained in {wall:.0f} s", flush=True)


def train(args: argparse.Namespace) -> int:
    with ThreadPoolExecutor(max_workers=args.parallel) as pool:
        jobs = [pool.submit(_train_one, args.runs, args.preset, *row) for row in ROWS]
        for job in jobs:
            job.result()
    return 0


def _without_run(argv: list[str]) -> list[str]:
    """An ``omm-pem evaluate RUN ...`` command without its run folder (argument 2)."""
    return argv[:2] + argv[3:]


def _evaluate_one(runs: Path, protocol: dict, row: str) -> dict:
    """Evaluate one run (reusing an evaluation of the same checkpoint with the same settings)."""
    out = runs / row.replace("+", "_")
    rows = [row] + ([f"{row} w/ GT"] if row.endswith("+omm+pem") else [])
    settings = [f"eval.three_way={str(protocol['three_way']).lower()}",
                f"eval.visible_object={protocol['visible_object']}"]
    argv = ["omm-pem", "evaluate", str(out), "--rows", *rows, *(a for s in settings for a in ("--set", s))]
    done = out / "evaluated.json"
    previous = json.loads(done.read_text(encoding="utf-8")) if done.is_file() else {}
    same = _without_run(previous.get("argv", [])) == _without_run(argv)  # the runs folder may have moved
    if same and done.stat().st_mtime > (out / "best.pt").stat().st_mtime:
        print(f"{row}: reusing its evaluation ({done})", flush=True)
        wall = previous["eval_wall_s"]
    else:
        wall = round(_run(argv, out / "evaluate.log"))
        done.write_text(json.dumps({"argv": argv, "eval_wall_s": wall}, indent=1) + "\n", encoding="utf-8")
    record = json.loads((out / "row.json").read_text(encoding="utf-8"))
    record["command"] += " && " + _command(argv).replace(str(out), "RUN")
    record["eval_wall_s"] = wall
    return record


def evaluate(args: argparse.Namespace) -> int:
    from omm_pem.checkpoint import load_checkpoint
    from omm_pem.evaluate import load_results, write_results

    main_results = args.into / "results.json"
    if main_results.is_file():  # the backbones are scored by the main job's protocol
        merged = load_results(main_results)
        protocol = merged.protocol
    elif args.only:
        merged, protocol = None, {"three_way": args.three_way, "visible_object": "exclude"}
    else:
        raise SystemExit(f"--into: no results.json in {args.into}; run the main job first")
    names = [row for row, _, _ in ROWS if not args.only or row in args.only]
    with ThreadPoolExecutor(max_workers=args.parallel) as pool:
        records = dict(zip(names, pool.map(partial(_evaluate_one, args.runs, protocol), names), strict=True))
    if args.only:  # evaluated ahead of the others; a later run without --only reuses them and merges
        return 0
    backbone_rows = {}
    for row, record in records.items():
        out = args.runs / row.replace("+", "_")
        model, config, _ = load_checkpoint(out / "best.pt")
        record.update(parameters=sum(p.numel() for p in model.parameters()), epochs=config.train.epochs,
                      max_batches_per_epoch=config.train.max_batches_per_epoch,
                      batch_size=config.train.batch_size, val_every=config.train.val_every)  # fmt: skip
        backbone_rows[row] = record
        theirs = load_results(out / "results.json")
        theirs.config = {}
        merged = merged.merged(theirs)
    merged.config = {**merged.config, "backbone_rows": {r: backbone_rows[r] for r in sorted(backbone_rows)}}
    written = write_results(merged, args.into)
    print(f"wrote {', '.join(str(p) for p in written.values())}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="phase", required=True)
    for name in ("train", "evaluate"):
        p = sub.add_parser(name)
        p.add_argument("--runs", type=Path, required=True, help="folder for the run folders")
        p.add_argument("--parallel", type=int, default=2, help="runs at a time (default 2)")
        if name == "train":
            p.add_argument("--preset", default="quick", help="the main job's preset (default quick)")
        else:
            p.add_argument("--into", type=Path, required=True, help="the main job's folder (its results.json)")
            p.add_argument("--only", nargs="+", choices=[r for r, _, _ in ROWS], metavar="ROW",
                           help="evaluate these rows now, without merging (a later run reuses them)")
            p.add_argument("--three-way", action="store_true",
                           help="with --only before the main job has finished: its eval.three_way")
    args = parser.parse_args(argv)
    return train(args) if args.phase == "train" else evaluate(args)


if __name__ == "__main__":
    sys.exit(main())
