"""Experiment configs: YAML round trips, typed overrides, unknown keys, presets, build_model, data."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from seq_factory import make_dataset_sequences

from omm_pem.config import (
    PRESETS,
    ConfigError,
    ExperimentConfig,
    apply_overrides,
    load_config,
    preset,
    save_config,
)
from omm_pem.data.sources import build_datasets, fit_model_config
from omm_pem.model import BimanualForecaster
from omm_pem.model.registry import build_model


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_round_trip_through_yaml(name: str, tmp_path: Path) -> None:
    config = preset(name)
    assert ExperimentConfig.from_yaml(config.to_yaml()) == config
    assert load_config(save_config(config, tmp_path / "c.yaml")) == config
    assert not list(tmp_path.glob(".*.tmp"))


@settings(max_examples=20, deadline=None)
@given(
    lr=st.floats(1e-7, 1.0, allow_nan=False),
    hidden=st.integers(1, 512),
    patience=st.none() | st.integers(1, 50),
    takes=st.none() | st.lists(st.integers(0, 9), min_size=1, max_size=4).map(tuple),
    side=st.sampled_from(["random", "left", "right", "both"]),
    use_bimanual=st.booleans(),
)
def test_overrides_round_trip(lr, hidden, patience, takes, side, use_bimanual) -> None:
    overrides = [f"train.lr={lr!r}", f"model.hidden={hidden}", f"train.patience={patience if patience else 'null'}",
                 f"data.val_takes={list(takes) if takes else 'null'}", f"data.window.side={side}",
                 f"model.bimanual_input={str(use_bimanual).lower()}"]  # fmt: skip
    config = apply_overrides(ExperimentConfig(), overrides)
    assert (config.train.lr, config.model.hidden, config.train.patience) == (lr, hidden, patience)
    assert config.data.val_takes == takes and config.data.window.side == side
    assert config.model.bimanual_input is use_bimanual
    assert ExperimentConfig.from_yaml(config.to_yaml()) == config


def test_override_values_use_yaml_scalar_syntax() -> None:
    config = apply_overrides(preset("tiny"), [
        "train.lr=1e-3", "train.grad_clip=5", "train.max_batches_per_epoch=null", "data.train_takes=(0, 1)",
        "data.tasks=[Cut, Stir]", "train.out_dir=runs/a=b", "data.root=2024", "model.teacher_forcing=false",
    ])  # fmt: skip
    t, d = config.train, config.data
    assert t.lr == 1e-3 and isinstance(t.lr, float) and t.grad_clip == 5.0 and isinstance(t.grad_clip, float)
    assert t.max_batches_per_epoch is None and t.out_dir == "runs/a=b"
    assert d.train_takes == (0, 1) and d.tasks == ("Cut", "Stir") and d.root == "2024"
    assert config.model.teacher_forcing is False


def test_yaml_file_reads_1e_minus_3_as_a_number(tmp_path: Path) -> None:
    path = tmp_path / "c.yaml"
    path.write_text("train:\n  lr: 1e-4\n  epochs: 3\nmodel:\n  hidden: 32\n")
    config = load_config(path, base=preset("tiny"))
    assert config.train.lr == 1e-4 and config.train.epochs == 3 and config.model.hidden == 32
    assert config.train.batch_size == preset("tiny").train.batch_size  # the base fills the rest


@pytest.mark.parametrize("key, close", [
    ("train.lrr", "train.lr"), ("model.hiden", "model.hidden"), ("data.window.bps_point", "data.window.bps_points"),
    ("trian.epochs", "train.epochs"),
])  # fmt: skip
def test_unknown_keys_list_close_matches(key: str, close: str, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="unknown key") as info:
        apply_overrides(ExperimentConfig(), [f"{key}=1"])
    assert close in str(info.value)
    *parents, leaf = key.split(".")
    text = "".join(f"{'  ' * i}{p}:\n" for i, p in enumerate(parents)) + f"{'  ' * len(parents)}{leaf}: 1\n"
    (tmp_path / "c.yaml").write_text(text)
    with pytest.raises(ConfigError, match="unknown key") as info:
        load_config(tmp_path / "c.yaml")
    assert close in str(info.value) and "c.yaml" in str(info.value)


@pytest.mark.parametrize("override, named", [
    ("train.lr=abc", "train.lr"), ("train.epochs=1.5", "train.epochs"), ("model.hidden=-1", "hidden"),
    ("train.device=tpu", "train.device"), ("model.use_modules=yes please", "model.use_modules"),
    ("data.source=kit", "data.source"), ("data.window.side=up", "side"), ("modules=omm+xyz", "modules"),
    ("train.lr", "key=value"), ("model=1", "unknown key"), ("data.train_takes=3", "data.train_takes"),
    ("train.malloc_mmap_threshold_mb=0", "train.malloc_mmap_threshold_mb"),
    ("train.malloc_mmap_threshold_mb=64", "train.malloc_mmap_threshold_mb"),
    ("train.malloc_mmap_threshold_mb=true", "train.malloc_mmap_threshold_mb"),
    ("train.malloc_hugepages=2", "train.malloc_hugepages"),
    ("eval.three_way=maybe", "eval.three_way"),
])  # fmt: skip
def test_bad_values_name_the_key(override: str, named: str) -> None:
    with pytest.raises(ConfigError) as info:
        apply_overrides(ExperimentConfig(), [override])
    assert named in str(info.value)


def test_bad_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.yaml")
    (tmp_path / "bad.yaml").write_text("train: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(tmp_path / "bad.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config(tmp_path / "list.yaml")
    with pytest.raises(ConfigError, match="did you mean quick"):
        preset("quik")


def test_paper_preset_matches_the_paper() -> None:
    config = preset("paper")
    t = config.train
    assert (t.lr, t.batch_size, t.epochs) == (1e-3, 64, 500)
    params = build_model(config).num_parameters()
    print(f"paper preset: {params} parameters at KIT MoCap sizes")
    assert 2.8e6 < params < 3.2e6


def test_quick_and_tiny_presets_are_smaller() -> None:
    quick, tiny = build_model(preset("quick")).num_parameters(), build_model(preset("tiny")).num_parameters()
    print(f"quick preset: {quick} parameters, tiny preset: {tiny}")
    assert tiny < quick < 1.2e6


def test_build_model_modules_switch() -> None:
    config = preset("tiny")
    assert isinstance(build_model(config), BimanualForecaster)
    plain = build_model(apply_overrides(config, ["modules=none"]))
    assert plain.config.use_modules is False and not hasattr(plain.fc_heads, "omm")
    with pytest.raises(ConfigError, match="together or neither"):
        build_model(apply_overrides(config, ["modules=omm"]))


def test_backbone_without_adapters_names_the_model(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "omm_pem.adapters", None)  # the import then fails
    with pytest.raises(ConfigError, match="'mtgcn'"):
        build_model(apply_overrides(preset("tiny"), ["model_name=mtgcn"]))


def _npz_folder(root: Path, takes=(0, 1, 2), **kwargs) -> Path:
    for take in takes:
        for seq in make_dataset_sequences(seed=take, duration=3.0, raw_rate=20.0, **kwargs):
            seq.save(root / f"{seq.name.replace('/', '_')}.npz")
    return root


def test_npz_source_splits_by_take_and_fills_the_model_sizes(tmp_path: Path) -> None:
    config = apply_overrides(preset("tiny"), ["data.source=npz", f"data.root={_npz_folder(tmp_path)}",
                                              "data.window.num_slots=6", "data.test_takes=[2]"])  # fmt: skip
    splits = build_datasets(config)
    assert {m.name.split("_")[-1] for m in splits.train.prepared} == {"0", "1"}
    assert {m.name.split("_")[-1] for m in splits.val.prepared} == {"2"}
    assert splits.val.config.side == "both" and splits.train.config.side == "random"
    assert splits.test is not None and len(splits.test) == len(splits.val)
    fitted = fit_model_config(config, splits.train).model
    w = config.data.window
    assert (fitted.num_objects, fitted.bps_size, fitted.observed, fitted.future) == (6, 16, 4, 4)
    assert (fitted.num_joints, fitted.dims, fitted.fingers, fitted.markers) == (53, 3, 19, 4)
    assert fitted.num_classes == len(w.classes) and fitted.hidden == config.model.hidden
    no_fingers = _npz_folder(tmp_path / "nofingers", fingers=False)
    config = apply_overrides(config, [f"data.root={no_fingers}"])
    assert fit_model_config(config, build_datasets(config).train).model.fingers == 0


def test_missing_or_empty_data_folders_are_clear(tmp_path: Path) -> None:
    base = apply_overrides(preset("tiny"), ["data.source=npz"])
    with pytest.raises(ConfigError, match="data.root: .*missing does not exist"):
        build_datasets(apply_overrides(base, [f"data.root={tmp_path / 'missing'}"]))
    with pytest.raises(ConfigError, match="data.root: source 'npz' needs a dataset folder"):
        build_datasets(base)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match="no .npz recordings"):
        build_datasets(apply_overrides(base, [f"data.root={tmp_path / 'empty'}"]))
    folder = _npz_folder(tmp_path / "data", takes=(0, 1))
    with pytest.raises(ConfigError, match=r"data.val_takes: .*takes present: \[0, 1\]"):
        build_datasets(apply_overrides(base, [f"data.root={folder}"]))
    with pytest.raises(ConfigError, match="kit_mocap"):
        build_datasets(apply_overrides(base, ["data.source=kit_mocap", f"data.root={tmp_path / 'nope'}"]))


def test_synthetic_and_kit_mocap_sources_split_alike(tmp_path: Path) -> None:
    import warnings

    from omm_pem.data.mmm_writer import write_mmm
    from omm_pem.data.synthetic import generate_dataset

    config = apply_overrides(preset("tiny"), ["data.tasks=[Stir]"])
    synthetic = build_datasets(config)
    assert [p.name for p in synthetic.train.prepared] == ["Stir/subject_0/take_0", "Stir/subject_0/take_1"]
    assert [p.name for p in synthetic.val.prepared] == ["Stir/subject_0/take_2"]
    with warnings.catch_warnings():  # the writer warns where annotations cannot round-trip
        warnings.simplefilter("ignore")
        for seq in generate_dataset(tasks=("Stir",), subjects=1, takes=3):
            write_mmm(seq, tmp_path / "Stir" / "files_motions_1" / f"take_{seq.meta['take']:02d}.xml")
    kit = apply_overrides(config, ["data.source=kit_mocap", f"data.root={tmp_path}"])
    splits = build_datasets(kit)
    assert [p.name[-2:] for p in splits.train.prepared] == ["00", "01"] and len(splits.train) == len(synthetic.train)
    assert [p.name[-2:] for p in splits.val.prepared] == ["02"] and splits.test is None
    swapped = build_datasets(apply_overrides(kit, ["data.train_takes=[2]", "data.val_takes=[0, 1]"]))
    assert [p.name[-2:] for p in swapped.val.prepared] == ["00", "01"]
