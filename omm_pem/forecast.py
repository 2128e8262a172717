"""Forecasts as files: run a trained model on a window and write poses, objects, α and contacts.

The arrays are in **table-centred millimetres** (the window pipeline's frame, ``Batch.unit_mm``
undone) and, where the window knows its table track (``meta["table"]``, as every window of
:class:`~omm_pem.data.WindowDataset` does), also in the recording's world frame (``*_world``:
:func:`~omm_pem.data.windows.uncentre`). Frames run over the whole window: the T1 observed frames
hold the reconstruction of the bimanual past (eqs. 1–8), the T2 future frames the forecast
(eqs. 9–17). ``times`` are seconds relative to the last observed frame (−0.9 … 0 … 2.0 at 10 Hz).

Contact per hand is the predicted object (argmax of β, eqs. 7 and 15–17) as the object's slot,
``-1`` for "no contact" and ``-2`` where no classification was made: the visible hand during
reconstruction (the paper classifies the masked hand only there) and a model without the PEM.
α is NaN where the model has no OMM.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn

from .data.batch import Batch
from .data.sequence import Sequence
from .model.output import ForecastOutput

if TYPE_CHECKING:
    from .config import ExperimentConfig

__all__ = ["forecast", "forecast_recording", "forecast_window", "predicted_contact", "write_forecast",
           "save_window", "load_window", "load_recording", "window_from_recording", "NOT_CLASSIFIED",
           "FORECAST_FORMAT"]  # fmt: skip

#: Contact value of a (frame, hand) without classification.
NOT_CLASSIFIED = -2
FORECAST_FORMAT = "omm-pem-forecast/1"
_WINDOW_FORMAT = "omm-pem-window/1"
_UMASK = os.umask(0o022)
os.umask(_UMASK)


def predicted_contact(output: ForecastOutput, observed_steps: int, num_objects: int) -> np.ndarray:
    """Predicted contact per hand over all frames: slot, -1 none, :data:`NOT_CLASSIFIED`.

    Shape:
        returns (B, T1 + T2, 2) int64.
    """
    B, T2 = output.forecast.human.shape[:2]
    pred = np.full((B, observed_steps + T2, 2), NOT_CLASSIFIED, dtype=np.int64)
    for stage, offset in ((output.reconstruction, 0), (output.forecast, observed_steps)):
        if stage is None or stage.beta is None:
            continue
        cls = stage.contact_prediction().cpu().numpy()  # (B, T_stage, S) in [0, N]
        cls = np.where(cls == num_objects, -1, cls)
        sides = stage.sides.cpu().numpy()  # (B, S)
        for s in range(sides.shape[1]):
            for side in (0, 1):
                rows = sides[:, s] == side
                pred[rows, offset : offset + cls.shape[1], side] = cls[rows, :, s]
    return pred


def _past_and_future(past: torch.Tensor | None, future: torch.Tensor | None) -> np.ndarray | None:
    if past is None or future is None:
        return None
    return torch.cat([past, future], dim=1).detach().to("cpu", torch.float64).numpy()


def forecast(model: nn.Module, batch: Batch, rate: float = 10.0) -> dict[str, np.ndarray]:
    """Run ``model`` in evaluation mode on ``batch`` and return its predictions as numpy arrays.

    Args:
        model (nn.Module): ``model(batch) -> ForecastOutput`` (the reference model or an adapter).
        batch (Batch): B windows, in model units.
        rate (float): frames per second of the windows (for ``times``).

    Returns:
        dict: ``human`` (B, T, J, D) and ``objects`` (B, T, N, K, D) in table-centred mm,
        ``human_world``/``objects_world`` when every window has its table track, ``fingers``
        (B, T, 2, F) radians when present, ``alpha`` (B, T, N), ``contact`` (B, T, 2),
        ``contact_name`` (B, T, 2) str (object name, ``"none"``, or ``""`` not classified),
        ``object_names`` (B, N) str, ``object_mask`` (B, N), ``side`` (B,), ``times`` (T,),
        ``start_time`` (B,) seconds into the recording (NaN when unknown), ``observed_steps`` ().

    Shape:
        T = T1 + T2; see Returns.
    """
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            out = model(batch)
    finally:
        model.train(was_training)
    if not isinstance(out, ForecastOutput):
        raise ValueError(f"model: expected a ForecastOutput, got {type(out).__name__}")
    B, T1, N = batch.batch_size, batch.observed_steps, batch.num_objects
    rec, fc = out.reconstruction, out.forecast
    mm = batch.unit_mm
    human = _past_and_future(batch.observed_human if rec is None else rec.human, fc.human) * mm
    objects = _past_and_future(batch.observed_objects if rec is None else rec.objects, fc.objects) * mm
    T = human.shape[1]
    alpha = _past_and_future(None if rec is None else rec.alpha, fc.alpha)
    if alpha is None:  # no OMM, or no reconstruction stage: α where the model computed it
        alpha = np.full((B, T, N), np.nan)
        if fc.alpha is not None:
            alpha[:, T1:] = fc.alpha.cpu().double().numpy()
    contact = predicted_contact(out, T1, N)
    names = np.full((B, N), "", dtype=object)
    for b, meta in enumerate(batch.meta[:B]):
        given = list(meta.get("object_names", []))[:N]
        names[b, : len(given)] = given
    slot_names = np.concatenate([names, np.full((B, 1), "none", dtype=object)], axis=1)
    picked = np.take_along_axis(slot_names[:, None, :], np.where(contact < 0, N, contact), axis=2)
    result: dict[str, np.ndarray] = {
        "human": human, "objects": objects, "alpha": alpha, "contact": contact,
        "contact_name": np.where(contact == NOT_CLASSIFIED, "", picked).astype(str),
        "object_names": names.astype(str), "object_mask": batch.object_mask.cpu().numpy(),
        "side": batch.side.cpu().numpy(), "times": (np.arange(T) - (T1 - 1)) / rate,
        "start_time": np.array([float(batch.meta[b].get("start", np.nan)) if b < len(batch.meta) else np.nan
                                for b in range(B)]),
        "observed_steps": np.int64(T1),
    }  # fmt: skip
    fingers = _past_and_future(batch.observed_fingers if rec is None else rec.fingers, fc.fingers)
    if fingers is not None:
        result["fingers"] = fingers
    tables = [np.asarray(m.get("table")) if m.get("table") is not None else None for m in batch.meta[:B]]
    if len(tables) == B and all(t is not None and t.shape == (T, human.shape[-1]) for t in tables):
        table = np.stack(tables)  # (B, T, D)
        result["human_world"] = human + table[:, :, None]
        result["objects_world"] = np.where(
            batch.object_mask.cpu().numpy()[:, None, :, None, None], objects + table[:, :, None, None], 0.0
        )
    return result


def _json_value(value: np.ndarray) -> Any:
    if value.dtype.kind == "f":
        rounded = np.round(value.astype(np.float64), 3)
        return np.where(np.isfinite(rounded), rounded, None).tolist()
    return value.tolist()


def _atomic_bytes(path: Path, write) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600 files; user data gets the usual mode
        with os.fdopen(fd, "wb") as handle:
            write(handle)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_forecast(result: dict[str, np.ndarray], out: str | os.PathLike, meta: dict | None = None) -> dict[str, Path]:
    """Write :func:`forecast`'s arrays as ``<out>.npz`` and ``<out>.json``, each atomically.

    Args:
        result (dict): from :func:`forecast`.
        out (str | PathLike): path without suffix (a ``.npz`` or ``.json`` suffix is dropped).
        meta (dict | None): JSON-serialisable facts to record under ``"source"`` (checkpoint,
            recording, ...).

    Returns:
        dict[str, Path]: ``{"npz": ..., "json": ...}``.
    """
    out = Path(out)
    if out.suffix in (".npz", ".json"):
        out = out.with_suffix("")
    out.parent.mkdir(parents=True, exist_ok=True)
    header = {"format": FORECAST_FORMAT, "units": "mm", "frame": "table-centred", "source": dict(meta or {})}
    text = json.dumps({**header, **{k: _json_value(np.asarray(v)) for k, v in result.items()}},
                      allow_nan=False) + "\n"  # fmt: skip
    paths = {"npz": out.with_name(out.name + ".npz"), "json": out.with_name(out.name + ".json")}
    arrays = {k: np.asarray(v) for k, v in result.items()}
    _atomic_bytes(paths["npz"], lambda h: np.savez_compressed(h, header=np.array(json.dumps(header)), **arrays))
    _atomic_bytes(paths["json"], lambda h: h.write(text.encode("utf-8")))
    return paths


def save_window(batch: Batch, path: str | os.PathLike, index: int = 0) -> Path:
    """Save window ``index`` of ``batch`` as a ``.npz`` that :func:`load_window` reads back."""
    if not 0 <= index < batch.batch_size:
        raise ValueError(f"index: expected a window in [0, {batch.batch_size}), got {index}")
    arrays: dict[str, np.ndarray] = {}
    for f in fields(batch):
        value = getattr(batch, f.name)
        if isinstance(value, torch.Tensor):
            arrays[f.name] = value[index : index + 1].cpu().numpy()
    meta = dict(batch.meta[index]) if index < len(batch.meta) else {}
    meta = {k: (np.asarray(v).tolist() if isinstance(v, np.ndarray) else v) for k, v in meta.items()}
    header = {"format": _WINDOW_FORMAT, "observed_steps": batch.observed_steps, "unit_mm": batch.unit_mm,
              "meta": meta}  # fmt: skip
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _atomic_bytes(path, lambda h: np.savez_compressed(h, header=np.array(json.dumps(header)), **arrays))
    return path


def load_window(path: str | os.PathLike) -> Batch:
    """Read a window written by :func:`save_window` as a validated one-window :class:`Batch`.

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        ValueError: if it is not a window file or its arrays break the batch contract.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"window: {path} does not exist")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
        header = json.loads(str(data.pop("header")))
    except (OSError, ValueError, EOFError, KeyError) as exc:
        raise ValueError(f"window: {path} is not a readable window .npz ({exc})") from exc
    if header.get("format") != _WINDOW_FORMAT:
        raise ValueError(f"window: {path} has format {header.get('format')!r}, expected {_WINDOW_FORMAT!r}")
    names = {f.name for f in fields(Batch)}
    meta = dict(header.get("meta", {}))
    if "table" in meta:
        meta["table"] = np.asarray(meta["table"], dtype=np.float64)
    try:
        batch = Batch(**{k: torch.from_numpy(v) for k, v in data.items() if k in names},
                      observed_steps=int(header["observed_steps"]), unit_mm=float(header["unit_mm"]),
                      meta=[meta])  # fmt: skip
        return batch.validate()
    except (TypeError, ValueError) as exc:
        raise ValueError(f"window: {path} does not hold a valid window ({exc})") from exc


# -- from files ----------------------------------------------------------------------------------
def load_recording(path: str | os.PathLike) -> Sequence:
    """A recording from a :class:`~omm_pem.data.Sequence` ``.npz`` or an MMM 2.0 ``.xml`` file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"recording: {path} does not exist")
    if path.suffix.lower() == ".npz":
        return Sequence.load(path)
    if path.suffix.lower() == ".xml":
        from .data.kit_mocap import load_recording as load_mmm

        return load_mmm(path)
    raise ValueError(f"recording: {path} has suffix {path.suffix!r}; expected .npz (Sequence) or .xml (MMM)")


def window_from_recording(config: ExperimentConfig, path: str | os.PathLike, start_time: float,
                          side: str | int) -> Batch:  # fmt: skip
    """The window of ``config.data.window`` that starts ``start_time`` seconds into a recording.

    Args:
        config (ExperimentConfig): the run's config (windowing, BPS, classes).
        path (str | PathLike): ``.npz`` Sequence or MMM ``.xml``.
        start_time (float): seconds from the recording's first frame to the window's first observed
            frame; rounded to the nearest frame at ``data.window.rate``.
        side (str | int): the arm to mask, ``"left"``/``0`` or ``"right"``/``1``.

    Returns:
        Batch: one window, without distractors (a single recording has no donors).
    """
    from .data.dataset import WindowDataset, collate_windows

    names = {"left": 0, "right": 1, 0: 0, 1: 1}
    if isinstance(side, bool) or side not in names:
        raise ValueError(f"side: expected 'left' or 'right', got {side!r}")
    window = config.data.window
    # every frame a start, only the requested side masked, no donors to draw distractors from
    window = replace(window, side=("left", "right")[names[side]], max_distractors=0, stride_s=1.0 / window.rate)
    sequence = load_recording(path)
    dataset = WindowDataset([sequence], window, train=False, seed=config.train.seed)
    frame = int(round(float(start_time) * window.rate))
    rows = np.flatnonzero(dataset.windows[:, 1] == frame)
    if rows.size == 0:
        last = (sequence.duration * window.rate - window.length + 1) / window.rate
        raise ValueError(
            f"start_time: no usable window of {window.length} frames starts at {start_time} s in {path} "
            f"(starts lie in [0, {max(last, 0):.1f}] s; windows where the masked hand touches two objects "
            "are skipped)"
        )
    return collate_windows([dataset[int(rows[0])]])


def _write(model: nn.Module, config: ExperimentConfig, batch: Batch, out, meta: dict) -> dict[str, Path]:
    result = forecast(model, batch.to(next(model.parameters()).device), rate=config.data.window.rate)
    return write_forecast(result, out, meta={**meta, "model_name": config.model_name, "modules": config.modules})


def forecast_recording(checkpoint: str | os.PathLike, path: str | os.PathLike, start_time: float,
                       side: str | int, out: str | os.PathLike) -> dict[str, Path]:  # fmt: skip
    """Forecast from the window of a recording that starts at ``start_time`` with ``side`` masked.

    Returns:
        dict[str, Path]: the written ``.npz`` and ``.json`` (see :func:`write_forecast`).
    """
    from .checkpoint import load_checkpoint

    model, config, _ = load_checkpoint(checkpoint)
    batch = window_from_recording(config, path, start_time, side)
    meta = {"checkpoint": str(checkpoint), "recording": str(path), "start_time": float(start_time)}
    return _write(model, config, batch, out, meta)


def forecast_window(checkpoint: str | os.PathLike, window_npz: str | os.PathLike,
                    out: str | os.PathLike) -> dict[str, Path]:  # fmt: skip
    """Forecast from a window saved by :func:`save_window`."""
    from .checkpoint import load_checkpoint

    batch = load_window(window_npz)
    model, config, _ = load_checkpoint(checkpoint)
    return _write(model, config, batch, out, {"checkpoint": str(checkpoint), "window": str(window_npz)})
