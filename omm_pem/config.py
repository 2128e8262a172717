"""Experiment configuration: a tree of dataclasses that round-trips through YAML (DESIGN §6).

An :class:`ExperimentConfig` holds the model (:class:`~omm_pem.model.ForecasterConfig`), which
model and modules to build, the data (:class:`DataConfig` with its
:class:`~omm_pem.data.WindowConfig`), the optimisation (:class:`TrainConfig`) and the evaluation
(:class:`EvalConfig`). Files and ``--set key=value`` overrides name leaves by dotted paths
(``train.lr``, ``data.window.bps_points``); values use YAML's scalar syntax (``1e-3``, ``true``,
``null``, ``[0, 1]``) and are converted to the field's type. An unknown key raises
:class:`ConfigError` with the closest known keys.

The model's data sizes (J, D, fingers, N, K, C, P, T1, T2, the arms) are filled from the data when
training starts (:func:`omm_pem.data.sources.fit_model_config`); set them through ``data.window``.
"""

from __future__ import annotations

import difflib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from ._atomic import atomic_write
from ._config_tree import ConfigError, Dumper, build, leaf_paths, parse_value, plain, unknown_key
from .allocator import MAX_MMAP_THRESHOLD_MB, valid_threshold_mb
from .data.windows import WindowConfig
from .model.config import ForecasterConfig

__all__ = ["ConfigError", "DataConfig", "TrainConfig", "EvalConfig", "ExperimentConfig",
           "apply_overrides", "load_config", "save_config", "preset", "PRESETS", "MODEL_NAMES",
           "MODULES", "SOURCES"]  # fmt: skip

MODEL_NAMES = ("reference", "mtgcn", "cahmp", "mod")
MODULES = ("none", "omm", "pem", "omm+pem")
SOURCES = ("synthetic", "kit_mocap", "kit_rgbd", "npz")
DEVICES = ("auto", "cpu", "cuda")
_YAML_HEADER = ("# omm-pem experiment config. model.num_joints, dims, fingers, num_objects, markers,\n"
                "# num_classes, arm_index, bps_size, observed and future are filled from the data.\n")


def _require(ok: bool, key: str, expected: str, got: Any) -> None:
    if not ok:
        raise ConfigError(f"{key}: expected {expected}, got {got!r}")


@dataclass
class DataConfig:
    """Where the recordings come from, how they split, and how they become windows.

    Attributes:
        source (str): ``"synthetic"``, ``"kit_mocap"``, ``"kit_rgbd"`` or ``"npz"`` (a folder of
            :class:`~omm_pem.data.Sequence` ``.npz`` files, searched recursively).
        root (str | None): dataset folder (not used by ``"synthetic"``).
        tasks (tuple[str, ...] | None): synthetic tasks (None: the generator's own list).
        subjects, takes, seed (int): synthetic subjects, takes per (task, subject), seed.
        frame_rate (float | None): synthetic recording rate (None: the generator's default).
        train_takes, val_takes, test_takes (tuple[int, ...] | None): take indices of each split.
            None: the source's default (takes 0, 1 train and 2 validation, as the authors split
            KIT MoCap (``data_formats.md`` A.10.12); the KIT RGBD loader's own split), no test.
        cache_dir (str | None): where the KIT MoCap loader caches parsed recordings (None: off).
        window (WindowConfig): windowing; validation and test windows mask both sides.
    """

    source: str = "synthetic"
    root: str | None = None
    tasks: tuple[str, ...] | None = None
    subjects: int = 4
    takes: int = 3
    seed: int = 0
    frame_rate: float | None = None
    train_takes: tuple[int, ...] | None = None
    val_takes: tuple[int, ...] | None = None
    test_takes: tuple[int, ...] | None = None
    cache_dir: str | None = None
    window: WindowConfig = field(default_factory=WindowConfig)

    def __post_init__(self) -> None:
        _require(self.source in SOURCES, "data.source", f"one of {SOURCES}", self.source)
        _require(self.subjects >= 1 and self.takes >= 1, "data.subjects/data.takes", "positive counts",
                 (self.subjects, self.takes))  # fmt: skip
        _require(self.frame_rate is None or self.frame_rate > 0, "data.frame_rate", "> 0 or null",
                 self.frame_rate)  # fmt: skip


@dataclass
class TrainConfig:
    """Optimisation and bookkeeping (Adam on the paper's loss).

    Attributes:
        epochs (int): passes over the training windows. batch_size (int): the *global* batch,
            split evenly over the processes of a distributed run.
        lr, weight_decay (float): Adam. grad_clip (float | None): gradient-norm clip.
        seed (int): seeds Python, numpy, torch and the data order.
        num_workers (int): data-loading workers per process. device (str): ``"auto"``, ``"cpu"``
            or ``"cuda"``.
        patience (int | None): stop when the validation loss has not improved for this many
            epochs (None: never). val_every (int): validate every this many epochs.
        max_batches_per_epoch (int | None): cap on the training batches of an epoch (None: all).
        log_every (int): steps between progress-bar and TensorBoard updates.
        out_dir (str): folder of ``config.yaml``, ``last.pt``, ``best.pt``, ``metrics.csv``.
        find_unused_parameters (bool): DDP option, for models whose every parameter does not
            receive a gradient at every step (the reference model's all do).
        malloc_mmap_threshold_mb (float | None): glibc only: from the start of training, malloc
            maps every block of at least this many MB on its own, and a freed one leaves the
            process (:func:`omm_pem.allocator.map_large_blocks`); less resident memory on a CPU,
            for some speed (the kernel hands out the mapped blocks' pages afresh, zeroed, at every
            step). With ``malloc_tcache`` off and huge pages, batch-128 training of the default
            model peaked at 865 MB (867 MB over 40 steps) at 12 on the benchmark's 2-core machine,
            against 962 MB (982 MB) without a threshold, at 0.89 times the speed in the
            benchmark's fresh processes and 0.76 to 0.83 times when timed step by step (about
            21,000 page faults and 0.28 to 0.30 s of system time per step at 12, against 202 to
            584 and 0.07 to 0.09 s without);
            the FAQ and the benchmark page give the measured peaks and speeds. None (default): the
            threshold is left to glibc, which raises it up to 32 MB as mapped blocks are freed.
        malloc_tcache (bool): ``omm-pem train`` (and ``omm-pem run`` and ``omm-pem bench``) keeps
            glibc's per-thread cache of small freed chunks (True), or, by default (False), starts
            itself again with ``glibc.malloc.tcache_count=0``, the cache off
            (:func:`omm_pem.allocator.exec_with_malloc_tunables`): cached chunks are never merged
            with their free neighbours, and left between a step's large blocks they cut the heap's
            free space into pieces too small for the next step's. Without them the default
            model's batch-128 peak fell from 1122–1134 MB to 1006–1010 MB (glibc's own threshold)
            at the same speed. A ``GLIBC_TUNABLES`` that sets the tunable already is left as it is;
            ``train()`` called from Python never starts a process again (start Python with
            ``GLIBC_TUNABLES=glibc.malloc.tcache_count=0`` for the same).
        malloc_hugepages (bool): ``omm-pem train`` (and ``omm-pem run`` and ``omm-pem bench``,
            which measures such a process) starts itself again with glibc's tunable
            ``glibc.malloc.hugetlb=1`` where the kernel gives transparent huge pages only on
            request (:func:`omm_pem.allocator.exec_with_malloc_tunables`): malloc's memory then
            faults in 2 MB at a time instead of 4 kB. glibc returns part of its heap to the system
            between training steps and the next step faults it in again; the blocks mapped on their
            own (``malloc_mmap_threshold_mb``) fault in at every step. In four runs of the
            benchmark's fresh processes it gave glibc's own threshold 0.99 to 1.14 times its speed,
            at resident peaks 2 to 56 MB higher, and the allocator settings 1.05 to 1.45 times. A
            ``GLIBC_TUNABLES`` that sets the tunable already is left as it is. Default True;
            ``train()`` called from Python never starts a process again.
    """

    epochs: int = 500
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 0.0
    grad_clip: float | None = None
    seed: int = 0
    num_workers: int = 0
    device: str = "auto"
    patience: int | None = None
    val_every: int = 1
    max_batches_per_epoch: int | None = None
    log_every: int = 10
    out_dir: str = "runs/default"
    find_unused_parameters: bool = False
    malloc_mmap_threshold_mb: float | None = None
    malloc_tcache: bool = False
    malloc_hugepages: bool = True

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size", "val_every", "log_every"):
            _require(getattr(self, name) >= 1, f"train.{name}", "a positive integer", getattr(self, name))
        for name in ("patience", "max_batches_per_epoch"):
            value = getattr(self, name)
            _require(value is None or value >= 1, f"train.{name}", "a positive integer or null", value)
        _require(self.lr > 0, "train.lr", "> 0", self.lr)
        _require(self.weight_decay >= 0, "train.weight_decay", ">= 0", self.weight_decay)
        _require(self.grad_clip is None or self.grad_clip > 0, "train.grad_clip", "> 0 or null", self.grad_clip)
        _require(self.num_workers >= 0, "train.num_workers", ">= 0", self.num_workers)
        _require(self.seed >= 0, "train.seed", "a non-negative integer", self.seed)
        _require(self.device in DEVICES, "train.device", f"one of {DEVICES}", self.device)
        threshold = self.malloc_mmap_threshold_mb
        _require(threshold is None or valid_threshold_mb(threshold),
                 "train.malloc_mmap_threshold_mb", f"a number in (0, {MAX_MMAP_THRESHOLD_MB:g}] or null", threshold)
        for name in ("malloc_tcache", "malloc_hugepages"):
            _require(isinstance(getattr(self, name), bool), f"train.{name}", "true or false", getattr(self, name))


@dataclass
class EvalConfig:
    """Evaluation settings (:func:`omm_pem.evaluate.evaluate`).

    Attributes:
        batch_size (int): windows per batch. rows (tuple[str, ...]): result rows to compute.
        visible_object (str): ``"exclude"`` or ``"contact"`` (``metrics.md``).
        three_way (bool): also split the distractors into sampled distractors and task objects not
            in contact (``distractor_sampled``, ``distractor_task``; ``metrics.md``).
        units (str): ``"mm"`` (KIT MoCap, synthetic) or ``"cm"`` (KIT RGBD).
    """

    batch_size: int = 64
    rows: tuple[str, ...] = ("ours",)
    visible_object: str = "exclude"
    three_way: bool = False
    units: str = "mm"

    def __post_init__(self) -> None:
        _require(self.batch_size >= 1, "eval.batch_size", "a positive integer", self.batch_size)
        _require(self.visible_object in ("exclude", "contact"), "eval.visible_object",
                 "'exclude' or 'contact'", self.visible_object)  # fmt: skip
        _require(isinstance(self.three_way, bool), "eval.three_way", "true or false", self.three_way)
        _require(self.units in ("mm", "cm"), "eval.units", "'mm' or 'cm'", self.units)


@dataclass
class ExperimentConfig:
    """Everything a run needs; saved as ``config.yaml`` beside every checkpoint.

    Attributes:
        model (ForecasterConfig): widths and switches (sizes come from the data).
        model_name (str): ``"reference"`` or a backbone: ``"mtgcn"``, ``"cahmp"``, ``"mod"``.
        modules (str): ``"none"``, ``"omm"``, ``"pem"`` or ``"omm+pem"``; for the reference model
            ``"none"`` is the "w/o OMM + PEM" ablation and sets ``model.use_modules``.
        data (DataConfig): recordings, splits and windows.
        train (TrainConfig): optimisation, checkpoints and logging.
        eval (EvalConfig): the evaluation protocol's options.

    Example:
        >>> cfg = apply_overrides(preset("tiny"), ["train.lr=1e-3", "model.hidden=32"])
        >>> ExperimentConfig.from_yaml(cfg.to_yaml()) == cfg
        True
    """

    model: ForecasterConfig = field(default_factory=ForecasterConfig)
    model_name: str = "reference"
    modules: str = "omm+pem"
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def __post_init__(self) -> None:
        _require(self.model_name in MODEL_NAMES, "model_name", f"one of {MODEL_NAMES}", self.model_name)
        _require(self.modules in MODULES, "modules", f"one of {MODULES}", self.modules)

    def to_dict(self) -> dict[str, Any]:
        """Plain values only (dicts, lists, str, numbers, bool, None)."""
        return plain(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ExperimentConfig:
        """Inverse of :meth:`to_dict`; missing keys keep their defaults, unknown keys raise."""
        return build(cls, data, "")

    def to_yaml(self) -> str:
        """The config as a YAML document (lists of numbers on one line)."""
        return _YAML_HEADER + yaml.dump(self.to_dict(), Dumper=Dumper, sort_keys=False)

    @classmethod
    def from_yaml(cls, text: str) -> ExperimentConfig:
        """Parse a YAML document (``yaml.safe_load``) into a config."""
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise ConfigError(f"config: not valid YAML ({exc})") from None
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise ConfigError(f"config: expected a mapping of keys, got {type(data).__name__}")
        return cls.from_dict(data)


# -- files and overrides -------------------------------------------------------------------------
def apply_overrides(config: ExperimentConfig, overrides: list[str] | tuple[str, ...]) -> ExperimentConfig:
    """A copy of ``config`` with ``key=value`` overrides applied, in order.

    Args:
        config (ExperimentConfig): the base.
        overrides (list[str]): e.g. ``["train.lr=1e-3", "model.hidden=128", "data.root=null"]``.

    Raises:
        ConfigError: a malformed override, an unknown key (with close matches), a value of the
            wrong type or out of range.
    """
    data = config.to_dict()
    known = leaf_paths(ExperimentConfig)
    for item in overrides:
        key, sep, text = str(item).partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"override: expected key=value, got {item!r}")
        if key not in known:
            raise unknown_key(key, known)
        *parents, leaf = key.split(".")
        node = data
        for part in parents:
            node = node[part]
        node[leaf] = parse_value(text)
    return ExperimentConfig.from_dict(data)


def load_config(path: str | os.PathLike, base: ExperimentConfig | None = None) -> ExperimentConfig:
    """Read a YAML config; keys it omits keep the values of ``base`` (default: the defaults)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config: {path} does not exist or is not a file")
    try:
        loaded = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise ConfigError(f"config: {path} is not valid YAML ({exc})") from None
    if not isinstance(loaded, dict):
        raise ConfigError(f"config: {path} must hold a mapping of keys, got {type(loaded).__name__}")

    def merge(into: dict, new: dict) -> dict:
        for key, value in new.items():
            deep = isinstance(value, dict) and isinstance(into.get(key), dict)
            into[key] = merge(into[key], value) if deep else value
        return into

    try:
        return ExperimentConfig.from_dict(merge((base or ExperimentConfig()).to_dict(), loaded))
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def save_config(config: ExperimentConfig, path: str | os.PathLike) -> Path:
    """Write ``config`` as YAML atomically (temporary file, then ``os.replace``)."""
    return atomic_write(path, lambda handle: handle.write(config.to_yaml()))


# -- presets -------------------------------------------------------------------------------------
_SMALL = dict(node_dim=64, hidden=128, head_hidden=128, refiner_hidden=64, refiner_width=128)
_TINY = dict(node_dim=16, hidden=16, head_hidden=16, refiner_hidden=16, refiner_width=16)

#: Preset name -> overrides of the defaults (the defaults are the paper's setting).
PRESETS: dict[str, list[str]] = {
    "paper": [],
    "quick": [f"model.{k}={v}" for k, v in _SMALL.items()] + [
        "data.subjects=2", "data.window.bps_points=256", "data.window.bps_samples=2000",
        "train.epochs=12", "train.batch_size=32", "train.max_batches_per_epoch=32", "train.val_every=2",
        "train.log_every=5", "train.out_dir=runs/quick",
    ],
    "tiny": [f"model.{k}={v}" for k, v in _TINY.items()] + [
        "data.subjects=1", "data.window.observed=4", "data.window.future=4",
        "data.window.bps_points=16", "data.window.bps_samples=200", "data.window.max_distractors=1",
        "train.epochs=2", "train.batch_size=8", "train.max_batches_per_epoch=3", "train.log_every=1",
        "train.out_dir=runs/tiny", "eval.batch_size=16",
    ],
}


def preset(name: str) -> ExperimentConfig:
    """A named starting point.

    ``"paper"``: the defaults: about 3.0 M parameters at KIT MoCap sizes, Adam at lr 1e-3, batch
    64, 500 epochs (``paper.md``). ``"quick"``: half the widths (≈ 0.9 M parameters), BPS of 256
    points, 12 epochs of at most 32 batches of 32 on a small synthetic set (2 subjects), validated
    every second epoch: the main job with it (both models, evaluation, GIFs) took 7.7 minutes on
    2 CPU cores (``docs/results.md``). ``"tiny"``: widths of 16 and 4 + 4
    frames, for tests (seconds).
    """
    if name not in PRESETS:
        close = difflib.get_close_matches(name, list(PRESETS), n=3)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        raise ConfigError(f"preset: unknown name {name!r}; expected one of {list(PRESETS)}{hint}")
    return apply_overrides(ExperimentConfig(), PRESETS[name])
