"""The main job: synthetic data, the reference model and its ablation, the paper's table and a GIF.

:func:`run_main_job` (``omm-pem run --preset quick --out runs/quick``) does, with one preset:

1. generate the synthetic dataset into ``<out>/data`` (Sequence ``.npz`` files; takes 0–1 train,
   take 2 validation; each validation window masked once per arm), which every later step reads;
2. train the reference model (``modules="omm+pem"``) into ``<out>/ours`` and the paper's "w/o OMM
   + PEM" ablation (``modules="none"``) into ``<out>/ablation``;
3. evaluate both best checkpoints on the validation split in the three columns, plus the "w/ GT"
   row (ours driven by the ground-truth motion and contact labels), and write ``results.json``,
   ``results.md`` and ``results.csv`` (:func:`omm_pem.evaluate.write_results`);
4. render one validation window as ``forecast.gif`` (ours), ``forecast_ablation.gif`` and
   ``forecast_compare.gif`` (the ground truth, ours and the ablation side by side);
5. write ``summary.txt`` (command, machine, timings, table) and print the table.

``results.json`` records the run in ``config``: the command, the machine (CPU, cores, torch
threads, load), the wall time of every phase, the process's CPU time and both experiment configs.
"""

from __future__ import annotations

import os
import platform
import shlex
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

if TYPE_CHECKING:
    from .config import ExperimentConfig

__all__ = ["run_main_job", "main_job_config", "machine_info", "pick_window", "results_table", "ROWS"]

#: Result rows of the main job, in the paper's order.
ROWS = ("ours", "w/o OMM+PEM", "w/ GT")
_RUNS = (("ours", "omm+pem", "ours"), ("w/o OMM+PEM", "none", "ablation"))


def machine_info() -> dict[str, Any]:
    """CPU model, usable cores, torch version and threads, GPU (if any), load average."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as handle:
            cpu = next((line.split(":", 1)[1].strip() for line in handle if line.startswith("model name")), cpu)
    except OSError:
        pass
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {
        "cpu": cpu, "nproc": cores, "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(), "platform": platform.platform(),
        "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }  # fmt: skip


def pick_window(dataset) -> int:
    """Index of the validation item whose masked hand is in contact for the most frames.

    Ties go to the first; items are (window, side) with side = index % 2 (``side="both"``).
    """
    T, T1 = dataset.config.length, dataset.config.observed
    best, best_score = 0, -1
    for w, (recording, start) in enumerate(dataset.windows):
        contact = dataset.prepared[int(recording)].contact[start : start + T]  # (T, 2)
        for side in (0, 1):
            held = contact[:, side] >= 0
            # an object held in the future that the other hand does not hold is the interesting case
            score = 2 * int(held[T1:].sum()) + int(held[:T1].sum()) + int((contact[T1:, 1 - side] >= 0).sum())
            if score > best_score:
                best, best_score = 2 * w + side, score
    return best


def results_table(markdown_path: str | os.PathLike) -> str:
    """The first table of a ``results.md``: the paper's layout, one line per row."""
    lines = Path(markdown_path).read_text(encoding="utf-8").splitlines()
    end = next((i for i, line in enumerate(lines) if line.startswith("## ")), len(lines))
    return "\n".join(line for line in lines[:end] if line.startswith("|"))


def _resolve_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def main_job_config(preset: str = "quick", overrides: list[str] | tuple[str, ...] | None = ()) -> ExperimentConfig:
    """``preset`` with ``overrides`` (``key=value``) applied: the configuration of the main job,
    to which :func:`run_main_job` adds its seeds and device as overrides, and then its data folder.

    Raises:
        ConfigError: a bad preset or override.
    """
    from .config import apply_overrides
    from .config import preset as preset_config

    return apply_overrides(preset_config(preset), list(overrides or ()))


def run_main_job(out_dir: str | os.PathLike, preset: str = "quick", seed: int = 0, device: str = "auto", *,
                 resume: bool = False, overrides: list[str] | tuple[str, ...] = (),
                 progress: bool = True) -> Path:  # fmt: skip
    """Run the main job (see the module docstring) and return ``out_dir``.

    Args:
        out_dir (str | PathLike): output folder; must not hold an earlier job unless ``resume``.
        preset (str): ``"quick"`` (minutes on a CPU), ``"tiny"`` (tests) or ``"paper"``.
        seed (int): seeds the synthetic data (``data.seed``) and the training (``train.seed``).
        device (str): ``"auto"``, ``"cpu"`` or ``"cuda"``.
        resume (bool): continue the trainings in ``out_dir`` from their ``last.pt``.
        overrides (list[str]): ``key=value`` changes applied to the preset for both models.
        progress (bool): show progress bars.

    Raises:
        ConfigError: a bad preset or override, or ``out_dir`` holding an earlier job.
    """
    from .checkpoint import load_checkpoint
    from .config import ConfigError, apply_overrides
    from .data.dataset import collate_windows, make_loader
    from .data.sources import build_datasets
    from .evaluate import evaluate, write_results
    from .train import train
    from .viz import render_comparison_gif, render_gif

    started, cpu_start = time.perf_counter(), time.process_time()
    command = "omm-pem " + shlex.join(sys.argv[1:]) if Path(sys.argv[0]).name in ("omm-pem", "__main__.py") \
        else f"run_main_job({str(out_dir)!r}, preset={preset!r}, seed={seed}, device={device!r})"  # fmt: skip
    out = Path(out_dir)
    base = main_job_config(preset, [f"data.seed={seed}", f"train.seed={seed}", f"train.device={device}", *overrides])
    if base.data.source != "synthetic":
        raise ConfigError(f"data.source: the main job runs on the synthetic set, got {base.data.source!r}")
    earlier = [p for p in (out / "results.json", out / "ours" / "last.pt", out / "ablation" / "last.pt") if p.exists()]
    if earlier and not resume:
        raise ConfigError(f"out_dir: {out} already holds a job ({earlier[0]}); use --resume or another folder")
    machine, timings = machine_info(), {}

    tick = time.perf_counter()
    base = _write_dataset(base, out / "data", resume)
    splits = build_datasets(base)
    skeleton = splits.val.prepared[0].skeleton
    data = {"recordings": {k: len(getattr(splits, k).prepared) for k in ("train", "val")},
            "windows": {"train": len(splits.train), "val (both arms)": len(splits.val)}}  # fmt: skip
    timings["data_s"] = time.perf_counter() - tick
    print(f"synthetic data: {data['recordings']} recordings, {data['windows']} windows", flush=True)

    configs, checkpoints, parameters, trained = {}, {}, {}, {}
    for row, modules, folder in _RUNS:
        tick = time.perf_counter()
        config = apply_overrides(base, [f"modules={modules}", f"train.out_dir={out / folder}"])
        result = train(config, resume=resume and (out / folder / "last.pt").exists(), progress=progress)
        timings[f"train_{folder}_s"] = time.perf_counter() - tick
        configs[row] = result.config.to_dict()
        checkpoints[row] = result.best_checkpoint or result.last_checkpoint
        best = min((h for h in result.history if "val/total" in h), key=lambda h: h["val/total"], default={})
        trained[row] = {"epochs": len(result.history), "best_epoch": best.get("epoch"),
                        "best_val_loss": best.get("val/total"), "checkpoint": str(checkpoints[row]),
                        "train_wall_s": result.history[-1]["wall_time_s"] if result.history else 0.0}  # fmt: skip

    tick = time.perf_counter()
    dev = _resolve_device(device)
    models = {row: load_checkpoint(path, map_location=dev)[0] for row, path in checkpoints.items()}
    parameters = {row: sum(p.numel() for p in m.parameters()) for row, m in models.items()}
    loader = make_loader(splits.val, base.eval.batch_size)
    results = evaluate(models, loader, rows=ROWS, skeleton=skeleton, units=base.eval.units,
                       visible_object=base.eval.visible_object, three_way=base.eval.three_way, device=dev,
                       progress=progress and sys.stderr.isatty())  # fmt: skip
    timings["evaluate_s"] = time.perf_counter() - tick

    tick = time.perf_counter()
    index = pick_window(splits.val)
    batch = collate_windows([splits.val[index]]).to(dev)
    meta = batch.meta[0]
    gifs, outputs, where = {}, {}, f"{meta['sequence']}, start {meta['start']:.1f} s, {meta['side']} arm masked"
    for row, name in (("ours", "forecast.gif"), ("w/o OMM+PEM", "forecast_ablation.gif")):
        with torch.no_grad():
            outputs[row] = _cpu(models[row].eval()(batch))
        gifs[row] = str(render_gif(batch.to("cpu"), outputs[row], out / name, skeleton=skeleton,
                                   title=f"{row}: {where}"))  # fmt: skip
    compare = {"omm-pem (OMM + PEM)": outputs["ours"], "w/o OMM + PEM": outputs["w/o OMM+PEM"]}
    gifs["compare"] = str(render_comparison_gif(batch.to("cpu"), compare, out / "forecast_compare.gif",
                                                skeleton=skeleton, title=where))  # fmt: skip
    timings["gif_s"] = time.perf_counter() - tick
    timings["total_s"] = time.perf_counter() - started

    machine["load_average_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    # CPU seconds of all this process's threads: with the wall time it shows how much a busy machine cost
    run = {"command": command, "preset": preset, "seed": seed, "device": str(dev), "machine": machine,
           "timings_s": timings, "cpu_time_s": time.process_time() - cpu_start, "data": data,
           "parameters": parameters, "trained": trained,
           "gif": {"files": gifs, "window": {"index": index, "sequence": meta["sequence"],
                                             "start_s": meta["start"], "side": meta["side"]}}}  # fmt: skip
    written = write_results(results, out, config={"run": run, "experiments": configs})
    table = results_table(written["markdown"])
    _write_text(out / "summary.txt", _summary(run, table))
    print(table)
    print(f"wrote {out} (results.json, results.md, results.csv, forecast.gif, forecast_ablation.gif, "
          f"forecast_compare.gif, summary.txt) in {timings['total_s'] / 60:.1f} min")  # fmt: skip
    return out


def _write_dataset(config, folder: Path, resume: bool):
    """Generate the synthetic recordings once into ``folder`` (``.npz``) and read them from there.

    Both trainings and the evaluation then see the very same recordings, in the generator's order,
    and a resumed job reuses them; the take split is the synthetic source's
    (``sources.DEFAULT_TAKES``), so the windows are exactly those of ``data.source=synthetic``.
    """
    from .config import apply_overrides
    from .data.sources import load_sequences

    if not (resume and any(folder.rglob("*.npz"))):
        recordings = {}
        for split in load_sequences(config).values():
            recordings.update({seq.name: seq for seq in split or []})
        for k, (name, seq) in enumerate(recordings.items()):
            # numbered so that the npz source (sorted file names) keeps the generator's order, on which
            # the window index, the distractor donors and hence the training order depend
            seq.save(folder / f"{k:04d}_{name.replace('/', '_')}.npz")
    return apply_overrides(config, ["data.source=npz", f"data.root={folder}"])


def _cpu(output):
    """A ForecastOutput with every tensor on the CPU."""
    from dataclasses import fields, replace

    def move(stage):
        if stage is None:
            return None
        return replace(stage, **{f.name: getattr(stage, f.name).cpu() for f in fields(stage)
                                 if isinstance(getattr(stage, f.name), torch.Tensor)})  # fmt: skip

    return replace(output, reconstruction=move(output.reconstruction), forecast=move(output.forecast))


def _summary(run: dict[str, Any], table: str) -> str:
    m, t = run["machine"], run["timings_s"]
    lines = [
        f"command: {run['command']}",
        f"preset: {run['preset']}  seed: {run['seed']}  device: {run['device']}",
        f"machine: {m['cpu']}, {m['nproc']} cores, torch {m['torch']} with {m['torch_threads']} threads, "
        f"python {m['python']}, load average {np.round(m['load_average'] or [], 2).tolist()} at the start",
        "wall time: " + ", ".join(f"{k[:-2]} {v:.0f} s" for k, v in t.items())
        + f"; CPU time {run['cpu_time_s']:.0f} s",
        f"data: {run['data']}",
        f"parameters: {run['parameters']}",
    ]
    lines += [f"trained {row}: {info}" for row, info in run["trained"].items()]
    lines += [f"gif: {run['gif']}", "", table, ""]
    return "\n".join(lines)
