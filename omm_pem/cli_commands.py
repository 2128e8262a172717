"""What each ``omm-pem`` subcommand does, given its parsed arguments (the parser is in :mod:`.cli`).

Each function returns the exit status and raises ``ValueError`` (``ConfigError``,
``CheckpointError``, ...) or ``FileNotFoundError`` for bad input; :func:`omm_pem.cli.main` turns
those into one line on stderr. Every file is written atomically by the library function that owns
it, and inputs are checked before the first write, so a failing command leaves earlier output as it
was.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from .cli import resolve_config

if TYPE_CHECKING:
    from .config import TrainConfig

__all__ = ["COMMANDS", "model_label"]


def _checkpoint_config(args: argparse.Namespace):
    """Model and config of ``args.checkpoint``; ``--set`` changes the config (not the weights)."""
    from .checkpoint import load_checkpoint
    from .config import ConfigError, apply_overrides

    if args.preset or args.config:
        raise ConfigError(f"--preset/--config: '{args.command}' uses the checkpoint's config; change it with --set")
    model, config, _ = load_checkpoint(args.checkpoint)
    return model, apply_overrides(config, args.set)


# -- synth -------------------------------------------------------------------------------------
def synth(args: argparse.Namespace) -> int:
    from .config import ConfigError
    from .data import synthetic

    config = resolve_config(args)
    data = config.data
    if data.source != "synthetic":
        raise ConfigError(f"data.source: synth writes the synthetic set, got source {data.source!r}")
    kwargs = {"subjects": data.subjects, "takes": data.takes, "seed": data.seed}
    if data.tasks is not None:
        kwargs["tasks"] = data.tasks
    if data.frame_rate is not None:
        kwargs["config"] = synthetic.SyntheticConfig(frame_rate=data.frame_rate)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out: {out} exists and is not a folder")
    sequences = synthetic.generate_dataset(**kwargs)
    targets = [out / _relative_path(seq, args.format) for seq in sequences]
    existing = [p for p in targets if p.exists()]
    if existing and not args.overwrite:
        raise ValueError(f"--out: {existing[0]} (and {len(existing) - 1} more) already exist; "
                         "use --overwrite or another folder")  # fmt: skip
    if args.format == "mmm":
        from .data.mmm_writer import write_mmm

        for seq, path in zip(sequences, targets, strict=True):
            write_mmm(seq, path)
    else:
        for seq, path in zip(sequences, targets, strict=True):
            seq.save(path)
    frames = sum(seq.num_frames for seq in sequences)
    print(f"wrote {len(sequences)} recordings ({frames} frames, format {args.format}) to {out}")
    return 0


def _relative_path(seq, fmt: str) -> Path:
    """npz: ``<task>/subject_<s>/take_<k>.npz``; mmm: the KIT layout ``<task>/files_motions_<s>/<task>_<k>.xml``."""
    if fmt == "npz":
        return Path(*seq.name.split("/")).with_suffix(".npz")
    task, subject, take = seq.meta["task"], int(seq.meta["subject"]), int(seq.meta["take"])
    return Path(task, f"files_motions_{subject}", f"{task}_{take:02d}.xml")


# -- train -------------------------------------------------------------------------------------
def _start_again_with_malloc_tunables(args: argparse.Namespace, command: str, train: TrainConfig) -> None:
    """Where this process runs its own command line, start it again with the malloc tunables that
    ``train`` asks for (``train.malloc_hugepages``, ``train.malloc_tcache``;
    :func:`omm_pem.allocator.exec_with_malloc_tunables`, which returns at once where they change
    nothing or are set already). With huge pages, the heap glibc gives back between training steps
    and the blocks it maps on their own fault in 2 MB at a time instead of 4 kB; without the
    per-thread cache, small freed chunks merge with their neighbours and leave the heap's free
    space whole for the next step's large blocks."""
    if not getattr(args, "own_command_line", False) or (not train.malloc_hugepages and train.malloc_tcache):
        return
    from .allocator import exec_with_malloc_tunables

    try:
        exec_with_malloc_tunables([sys.executable, *sys.orig_argv[1:]], hugepages=train.malloc_hugepages,
                                  tcache=train.malloc_tcache)
    except OSError as error:
        print(f"omm-pem {command}: could not start again with malloc's tunables ({error}); going on without",
              file=sys.stderr)


def train(args: argparse.Namespace) -> int:
    from .config import apply_overrides
    from .train import train as run_training

    config = resolve_config(args)
    if args.out:
        config = apply_overrides(config, [f"train.out_dir={args.out}"])
    _start_again_with_malloc_tunables(args, "train", config.train)
    result = run_training(config, resume=args.resume, progress=not args.no_progress)
    last = result.history[-1] if result.history else {}
    print(f"trained {len(result.history)} epochs; validation loss {last.get('val/total', float('nan')):.4g}")
    print(f"best checkpoint: {result.best_checkpoint}\nlast checkpoint: {result.last_checkpoint}")
    return 0


# -- evaluate ----------------------------------------------------------------------------------
def evaluate(args: argparse.Namespace) -> int:
    from .config import ConfigError
    from .data.dataset import make_loader
    from .data.sources import build_datasets
    from .evaluate import evaluate as run_evaluation
    from .evaluate import write_results
    from .pipeline import results_table

    model, config = _checkpoint_config(args)
    split = getattr(build_datasets(config), args.split)
    if split is None:
        raise ConfigError(f"--split: the config has no {args.split} split; set data.{args.split}_takes")
    rows = tuple(args.rows or config.eval.rows)
    loader = make_loader(split, config.eval.batch_size)
    skeleton = split.prepared[0].skeleton
    device = ("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" else args.device
    results = run_evaluation(model, loader, rows=rows, skeleton=skeleton, units=config.eval.units, device=device,
                             visible_object=config.eval.visible_object, three_way=config.eval.three_way,
                             progress=sys.stderr.isatty())  # fmt: skip
    out = Path(args.out) if args.out else _run_folder(args.checkpoint)
    written = write_results(results, out, config=config, merge=args.merge)
    print(results_table(written["markdown"]))
    print(f"wrote {', '.join(str(p) for p in written.values())}")
    return 0


def _run_folder(checkpoint: str) -> Path:
    path = Path(checkpoint)
    return path if path.is_dir() else path.parent


# -- forecast and visualize --------------------------------------------------------------------
def _input_window(args: argparse.Namespace, config):
    from .forecast import load_window, window_from_recording

    if (args.recording is None) == (args.window is None):
        raise ValueError("input: give exactly one of --recording FILE or --window FILE")
    if args.window is not None:
        return load_window(args.window)
    return window_from_recording(config, args.recording, args.start, args.side)


def forecast(args: argparse.Namespace) -> int:
    from .forecast import forecast as run_forecast
    from .forecast import save_window, write_forecast

    model, config = _checkpoint_config(args)
    batch = _input_window(args, config)
    result = run_forecast(model, batch, rate=config.data.window.rate)
    source = {"recording": args.recording, "start_time": args.start, "side": args.side} if args.recording \
        else {"window": args.window}  # fmt: skip
    paths = write_forecast(result, args.out, meta={"checkpoint": str(args.checkpoint), **source})
    if args.save_window:
        paths["window"] = save_window(batch, args.save_window)
    contact = result["contact_name"][0, batch.observed_steps :]
    print(f"forecast {contact.shape[0]} frames; contact at the last frame: left {contact[-1, 0] or '-'}, "
          f"right {contact[-1, 1] or '-'}")  # fmt: skip
    print(f"wrote {', '.join(str(p) for p in paths.values())}")
    return 0


#: Window settings that two checkpoints must share to be drawn on the same window.
_INPUT_KEYS = ("observed", "future", "rate", "scale", "centre", "num_slots", "classes", "bps_points", "bps_radius",
               "bps_seed", "bps_samples")  # fmt: skip


def model_label(config) -> str:
    """A panel title for a checkpoint: ``omm-pem (OMM + PEM)``, ``w/o OMM + PEM``, ``CAHMP + OMM + PEM``, ..."""
    from .evaluate import ROW_TITLES  # the results tables' names of the backbones

    modules = {"none": "", "omm": " + OMM", "pem": " + PEM", "omm+pem": " + OMM + PEM"}[config.modules]
    if config.model_name == "reference":
        label = "omm-pem (OMM + PEM)" if modules else "w/o OMM + PEM"
    else:
        label = ROW_TITLES.get(config.model_name, config.model_name) + modules
    return label + (", bimanual input" if config.model.bimanual_input else "")


def _compared_models(args: argparse.Namespace, config) -> list[tuple[str, torch.nn.Module]]:
    """The ``--compare`` checkpoints with their labels, checked to read the same windows as ``config``."""
    from dataclasses import asdict

    from .checkpoint import load_checkpoint

    paths, labels = list(args.compare or []), list(args.compare_label or [])
    if len(labels) > len(paths):
        raise ValueError(f"--compare-label: got {len(labels)} labels for {len(paths)} --compare checkpoints")
    window = asdict(config.data.window)
    compared = []
    for k, path in enumerate(paths):
        model, other, _ = load_checkpoint(path)
        theirs = asdict(other.data.window)
        diffs = [f"{key}: {window[key]!r} vs {theirs[key]!r}" for key in _INPUT_KEYS if window[key] != theirs[key]]
        if diffs:
            raise ValueError(f"--compare: {path} was trained on other windows than {args.checkpoint} "
                             f"(data.window {'; '.join(diffs)})")  # fmt: skip
        compared.append((labels[k] if k < len(labels) else model_label(other), model))
    return compared


def visualize(args: argparse.Namespace) -> int:
    from .data.dataset import collate_windows
    from .data.sources import build_datasets
    from .viz import render_comparison_gif

    model, config = _checkpoint_config(args)
    compared = _compared_models(args, config)  # before any work: a bad --compare fails fast
    if args.index is not None:
        if args.recording is not None or args.window is not None:
            raise ValueError("--index: give either --index or one of --recording/--window")
        val = build_datasets(config).val
        if not 0 <= args.index < len(val):
            raise ValueError(f"--index: expected a validation window in [0, {len(val)}), got {args.index}")
        batch, skeleton = collate_windows([val[args.index]]), val.prepared[0].skeleton
    else:
        batch = _input_window(args, config)
        skeleton = None
    if not str(args.out).lower().endswith(".gif"):
        raise ValueError(f"--out: expected a .gif file, got {args.out}")
    outputs = {}
    for label, m in [(args.label or (model_label(config) if compared else "prediction"), model), *compared]:
        while label in outputs:  # two checkpoints of one config: keep both panels apart
            label += "'"
        with torch.no_grad():
            outputs[label] = m.eval()(batch)
    meta = batch.meta[0] if batch.meta else {}
    title = f"{meta.get('sequence', 'window')}  start {meta.get('start', 0):.1f} s, {meta.get('side', '')} arm masked"
    path = render_comparison_gif(batch, outputs, args.out, fps=args.fps, skeleton=skeleton, title=title)
    print(f"wrote {path} ({batch.observed_steps + batch.future_steps} frames, {1 + len(outputs)} panels: "
          f"ground truth, {', '.join(outputs)})")  # fmt: skip
    return 0


# -- bench -------------------------------------------------------------------------------------
def bench(args: argparse.Namespace) -> int:
    from . import bench as benchmark

    # measured in a process like the one `omm-pem train` would train in with the same config
    config = resolve_config(args)
    _start_again_with_malloc_tunables(args, "bench", config.train)
    return int(benchmark.run_from_args(args, config))


# -- run ---------------------------------------------------------------------------------------
def run(args: argparse.Namespace) -> int:
    from .config import ConfigError
    from .pipeline import main_job_config, run_main_job


    if args.config:
        raise ConfigError("--config: 'run' starts from a preset (--preset quick|tiny|paper); change it with --set")
    preset = args.preset or "quick"
    _start_again_with_malloc_tunables(args, "run", main_job_config(preset, args.set).train)
    run_main_job(args.out, preset=preset, seed=args.seed, device=args.device, resume=args.resume, overrides=args.set)
    return 0


COMMANDS = {"synth": synth, "train": train, "evaluate": evaluate, "forecast": forecast, "visualize": visualize,
            "bench": bench, "run": run}  # fmt: skip
