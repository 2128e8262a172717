"""``build_datasets``: the train, validation and test windows an experiment config describes.

Sources: the procedural synthetic generator, the KIT MoCap and KIT RGBD loaders, or a folder of
:class:`~omm_pem.data.Sequence` ``.npz`` files. Recordings split by take index, as the authors
split KIT MoCap: takes 0 and 1 train, take 2 validation (``data_formats.md`` A.10.12); KIT RGBD
keeps its loader's split unless takes are given. Validation and test windows mask each arm once
(``side="both"``), as the evaluation protocol needs. :func:`fit_model_config` then copies the sizes
of the data (J, D, fingers, N, K, C, P, T1, T2, the arms) into the model config.
"""

from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

from .dataset import WindowDataset
from .sequence import Sequence

if TYPE_CHECKING:
    from ..config import ExperimentConfig

__all__ = ["DatasetSplits", "build_datasets", "fit_model_config", "load_sequences", "DEFAULT_TAKES"]

#: Take indices per split when the config gives none (KIT MoCap, synthetic and npz folders).
DEFAULT_TAKES: dict[str, tuple[int, ...] | None] = {"train": (0, 1), "val": (2,), "test": None}
_TAKE_IN_NAME = re.compile(r"take_?(\d+)")


class DatasetSplits(NamedTuple):
    """Windows of each split; ``test`` is None when no test takes are configured."""

    train: WindowDataset
    val: WindowDataset
    test: WindowDataset | None


def _error(message: str) -> ValueError:
    from ..config import ConfigError  # late: the config module imports this package

    return ConfigError(message)


def _take(sequence: Sequence) -> int:
    """A recording's take index: ``meta["take_index"]`` (KIT MoCap), an integer ``meta["take"]``
    (synthetic, KIT RGBD), else ``take_<k>`` in its name."""
    for key in ("take_index", "take"):
        value = sequence.meta.get(key)
        if isinstance(value, int) or (isinstance(value, str) and value.isdigit()):
            return int(value)
    found = _TAKE_IN_NAME.findall(sequence.name)
    if not found:
        raise _error(f"Sequence {sequence.name!r}: no take index (meta['take'] or 'take_<k>' in the name)")
    return int(found[-1])


def _by_takes(sequences: list[Sequence], takes: tuple[int, ...], split: str, where: str) -> list[Sequence]:
    chosen = [s for s in sequences if _take(s) in set(takes)]
    if not chosen:
        found = sorted({_take(s) for s in sequences})
        raise _error(f"data.{split}_takes: no recording of {where} has take {list(takes)}; takes present: {found}")
    return chosen


def _root(config: ExperimentConfig) -> Path:
    data = config.data
    if data.root is None:
        raise _error(f"data.root: source {data.source!r} needs a dataset folder, got null")
    root = Path(data.root).expanduser()
    if not root.is_dir():
        raise _error(f"data.root: {root} does not exist or is not a folder (source {data.source!r})")
    return root


def load_sequences(config: ExperimentConfig) -> dict[str, list[Sequence] | None]:
    """The recordings of each split, ``"train"``, ``"val"`` and ``"test"`` (None: no test split).

    Raises:
        ConfigError: a missing dataset folder, an empty one, or takes that select nothing.
    """
    data = config.data
    chosen = {split: getattr(data, f"{split}_takes") for split in ("train", "val", "test")}
    if data.source in ("kit_mocap", "kit_rgbd"):
        root = _root(config)
        result: dict[str, list[Sequence] | None] = {"test": None}
        for split, takes in chosen.items():
            if takes is not None or split != "test":  # None: the loader's own split
                result[split] = list(_kit(config, root, split, takes).sequences)
        return result
    if data.source == "synthetic":
        try:
            from . import synthetic
        except ImportError as exc:
            raise _error(f"data.source: 'synthetic' needs omm_pem.data.synthetic ({exc})") from None
        sequences, where = _synthetic(config, synthetic), "the synthetic set"
    else:
        root = _root(config)
        files = sorted(root.rglob("*.npz"))
        if not files:
            raise _error(f"data.root: {root} holds no .npz recordings (source 'npz')")
        sequences, where = [Sequence.load(f) for f in files], str(root)
    result = {}
    for split, takes in chosen.items():
        takes = takes if takes is not None else DEFAULT_TAKES[split]
        result[split] = None if takes is None else _by_takes(sequences, takes, split, where)
    return result


def _kit(config: ExperimentConfig, root: Path, split: str, takes: tuple[int, ...] | None):
    """One split from the KIT MoCap or KIT RGBD loader (their ``takes`` arguments differ)."""
    if config.data.source == "kit_mocap":
        from .kit_mocap import load_dataset

        options = {} if config.data.cache_dir is None else {"cache_dir": config.data.cache_dir}
        if takes is None:
            return load_dataset(root, split, **options)
        return load_dataset(root, split, takes={split: takes}, **options)
    from .kit_rgbd import load_dataset

    return load_dataset(root, split) if takes is None else load_dataset(root, "all", takes=takes)


def _synthetic(config: ExperimentConfig, module) -> list[Sequence]:
    data = config.data
    kwargs = dict(subjects=data.subjects, takes=data.takes, seed=data.seed)
    if data.tasks is not None:
        kwargs["tasks"] = data.tasks
    if data.frame_rate is not None:
        if not hasattr(module, "SyntheticConfig"):
            raise _error("data.frame_rate: this synthetic generator takes no configuration; use null")
        kwargs["config"] = replace(module.SyntheticConfig(), frame_rate=data.frame_rate)
    return list(module.generate_dataset(**kwargs))


def build_datasets(config: ExperimentConfig) -> DatasetSplits:
    """Windows of the train (``train=True``), validation and test splits.

    Args:
        config (ExperimentConfig): ``data`` says where and how; ``train.seed`` seeds the draws.

    Returns:
        DatasetSplits: ``(train, val, test)``; validation and test use ``side="both"``.
    """
    window, seed = config.data.window, config.train.seed
    evaluation = replace(window, side="both")
    sequences = load_sequences(config)

    def windows(split: str, train: bool) -> WindowDataset | None:
        if sequences[split] is None:
            return None
        try:
            return WindowDataset(sequences[split], window if train else evaluation, train=train, seed=seed)
        except ValueError as exc:
            raise _error(f"data ({split} split of source {config.data.source!r}): {exc}") from None

    return DatasetSplits(windows("train", True), windows("val", False), windows("test", False))


def fit_model_config(config: ExperimentConfig, dataset: WindowDataset) -> ExperimentConfig:
    """A copy of ``config`` whose model sizes are those of ``dataset``'s windows.

    J, D, finger angles and the arms come from the recordings' skeleton (``from_skeleton``), N,
    C, P, T1 and T2 from the window config, K from the objects; ``use_modules`` follows
    ``config.modules`` for the reference model.
    """
    from ..model.config import ForecasterConfig

    scenes = dataset.prepared
    skeletons = {s.skeleton.name for s in scenes}
    if len(skeletons) != 1:
        raise _error(f"data: recordings mix skeletons {sorted(skeletons)}; expected one")
    markers = {int(s.objects.shape[2]) for s in scenes}
    if len(markers) != 1:
        raise _error(f"data: recordings mix {sorted(markers)} markers per object; expected one count")
    window = dataset.config
    sizes = dict(
        num_objects=window.num_slots, markers=markers.pop(), num_classes=len(window.classes),
        bps_size=window.bps_points, observed=window.observed, future=window.future,
    )  # fmt: skip
    derived = ("num_joints", "dims", "fingers", "arm_index", *sizes)
    rest = {k: v for k, v in config.model.to_dict().items() if k not in derived}
    if config.model_name == "reference":
        rest["use_modules"] = config.modules != "none"
    model = ForecasterConfig.from_skeleton(scenes[0].skeleton, **sizes, **rest)
    if scenes[0].fingers is None:
        model = replace(model, fingers=0)
    return replace(config, model=model)
