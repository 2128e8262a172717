"""Checkpoints: written atomically, read with ``torch.load(weights_only=True)``, checked on load.

A checkpoint is a dict of tensors and plain values only: the model and optimiser states, the
training position (epoch, step, best validation loss, early-stopping state, history), the
experiment config as plain data, and every random generator's state (torch CPU and CUDA, numpy,
Python's ``random``) stored as tensors and numbers, per process of the run. Files are written to a
temporary file in the same folder and moved into place with ``os.replace``, so an interrupted write
leaves the previous checkpoint intact.
"""

from __future__ import annotations

import os
import pickle
import random
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ._atomic import atomic_write

__all__ = ["CheckpointError", "FORMAT", "save_checkpoint", "read_checkpoint", "load_checkpoint",
           "capture_rng_state", "restore_rng_state", "config_differences", "architecture"]  # fmt: skip

FORMAT = "omm-pem-checkpoint/1"
#: Model sizes that come from the recordings' skeleton rather than from the config file.
_SKELETON_SIZES = ("num_joints", "dims", "fingers", "markers", "arm_index", "use_modules")


class CheckpointError(ValueError):
    """A checkpoint that is missing, unreadable, not ours, or built for another config."""


def capture_rng_state() -> dict[str, Any]:
    """This process's generators: torch CPU (and its CUDA device), numpy's global, Python's ``random``."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    version, state, gauss_next = random.getstate()
    # the current device only: a process of a distributed run owns one GPU
    cuda = [torch.cuda.get_rng_state()] if torch.cuda.is_available() and torch.cuda.is_initialized() else []
    return {
        "torch": torch.get_rng_state(), "cuda": list(cuda),
        "numpy": {"name": name, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "python": {"version": int(version), "state": torch.tensor(state, dtype=torch.int64),
                   "gauss_next": gauss_next},
    }  # fmt: skip


def restore_rng_state(state: dict[str, Any]) -> None:
    """Inverse of :func:`capture_rng_state`."""
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state(state["cuda"][0])
    n = state["numpy"]
    keys = n["keys"].numpy().astype(np.uint32)
    np.random.set_state((n["name"], keys, n["pos"], n["has_gauss"], n["cached_gaussian"]))
    p = state["python"]
    random.setstate((p["version"], tuple(int(v) for v in p["state"].tolist()), p["gauss_next"]))


def save_checkpoint(state: dict[str, Any], path: str | os.PathLike) -> Path:
    """Write ``state`` (with the format tag) to ``path`` atomically."""
    return atomic_write(path, lambda handle: torch.save({"format": FORMAT, **state}, handle), binary=True)


def read_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The checkpoint dict at ``path`` (a file, or a run folder: its ``best.pt``, else ``last.pt``).

    Raises:
        CheckpointError: the file is missing, truncated or corrupt, or not an omm-pem checkpoint.
    """
    path = Path(path)
    if path.is_dir():
        path = next((p for p in (path / "best.pt", path / "last.pt") if p.is_file()), path / "last.pt")
    if not path.is_file():
        raise CheckpointError(f"checkpoint: {path} does not exist")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except (RuntimeError, EOFError, OSError, pickle.UnpicklingError, zipfile.BadZipFile, ValueError) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise CheckpointError(f"checkpoint: {path} is not readable (truncated or corrupt: {reason})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        got = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise CheckpointError(f"checkpoint: {path} is not an omm-pem checkpoint (format {got!r}, expected {FORMAT!r})")
    missing = [k for k in ("model", "config", "epoch", "step") if k not in state]
    if missing:
        raise CheckpointError(f"checkpoint: {path} lacks the entries {missing}")
    return state


def _flatten(data: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(data, dict):
        out: dict[str, Any] = {}
        for key, value in data.items():
            out.update(_flatten(value, f"{prefix}{key}."))
        return out
    return {prefix.rstrip("."): data}


def config_differences(old: dict[str, Any], new: dict[str, Any], ignore: tuple[str, ...] = ()) -> list[str]:
    """``"key: old -> new"`` for every dotted key whose value differs (keys under ``ignore`` skipped)."""
    a, b = _flatten(old), _flatten(new)
    skip = lambda key: any(key == i or key.startswith(i.rstrip(".") + ".") for i in ignore)  # noqa: E731
    return [f"{k}: {a.get(k, '<missing>')!r} -> {b.get(k, '<missing>')!r}"
            for k in sorted(set(a) | set(b)) if not skip(k) and a.get(k) != b.get(k)]  # fmt: skip


def architecture(config: dict[str, Any]) -> dict[str, Any]:
    """The settings that fix a model's parameters, as far as a config file states them.

    Sizes from the skeleton (J, D, fingers, K, arms) come from the data and are left out; the
    others that the window fixes (N, C, P, T1, T2) are read from ``data.window``.
    """
    window = config.get("data", {}).get("window", {})
    model = {k: v for k, v in config.get("model", {}).items() if k not in _SKELETON_SIZES}
    model.update(num_objects=window.get("num_slots"), num_classes=len(window.get("classes", ())),
                 bps_size=window.get("bps_points"), observed=window.get("observed"),
                 future=window.get("future"))  # fmt: skip
    return {"model_name": config.get("model_name"), "modules": config.get("modules"), "model": model}


def load_checkpoint(path: str | os.PathLike, *, map_location: str | torch.device = "cpu",
                    config: Any = None) -> tuple[nn.Module, Any, dict[str, Any]]:  # fmt: skip
    """Rebuild the model of a checkpoint and load its weights.

    Args:
        path (str | PathLike): ``last.pt``/``best.pt``, or a run folder (its ``best.pt``).
        map_location: where the tensors go. config (ExperimentConfig | None): when given, the
            checkpoint must have been trained with the same architecture (:func:`architecture`).

    Returns:
        tuple: ``(model, config, checkpoint)``: the model in eval mode on ``map_location``, the
        run's :class:`~omm_pem.config.ExperimentConfig`, and the raw dict.

    Raises:
        CheckpointError: missing, corrupt or foreign files, and architecture mismatches (naming
            every differing key).
    """
    from .config import ConfigError, ExperimentConfig
    from .model.registry import build_model

    state = read_checkpoint(path, map_location)
    try:
        saved = ExperimentConfig.from_dict(state["config"])
    except ConfigError as exc:
        raise CheckpointError(f"checkpoint: {path} holds an unusable config ({exc})") from None
    if config is not None:
        diffs = config_differences(architecture(saved.to_dict()), architecture(config.to_dict()))
        if diffs:
            raise CheckpointError(
                f"checkpoint: {path} was trained with another model config; differing keys "
                f"(checkpoint -> given): {'; '.join(diffs)}"
            )
    model = build_model(saved)
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as exc:
        raise CheckpointError(f"checkpoint: {path}: the weights do not fit the model of its config ({exc})") from None
    return model.to(map_location).eval(), saved, state
