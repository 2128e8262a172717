"""The trainer: exact resume, atomic checkpoints, best and early stopping, bad input, overfitting."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from seq_factory import make_dataset_sequences

from omm_pem.checkpoint import CheckpointError, load_checkpoint, read_checkpoint, save_checkpoint
from omm_pem.config import ConfigError, apply_overrides, load_config, preset
from omm_pem.data.random_batch import random_batch
from omm_pem.losses import ForecastLoss
from omm_pem.model import BimanualForecaster, ForecasterConfig
from omm_pem.train import _Run, train
from omm_pem.train_log import read_metrics_csv


@pytest.fixture(scope="module")
def data_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Recordings of four tasks for takes 0–2 as Sequence .npz files."""
    root = tmp_path_factory.mktemp("npz")
    for take in range(3):
        for seq in make_dataset_sequences(seed=take, duration=2.4, raw_rate=20.0):
            seq.save(root / f"{seq.name.replace('/', '_')}.npz")
    return root


def _config(root: Path, out: Path, *extra: str):
    return apply_overrides(preset("tiny"), [
        "data.source=npz", f"data.root={root}", f"train.out_dir={out}", "train.batch_size=4",
        "train.max_batches_per_epoch=3", "train.device=cpu", "data.window.max_distractors=2",
        *extra,
    ])  # fmt: skip


def _losses(history: list[dict]) -> list[dict]:
    return [{k: v for k, v in row.items() if k != "wall_time_s"} for row in history]


def test_killed_run_resumes_to_the_same_losses(data_root: Path, tmp_path: Path, monkeypatch) -> None:
    full = train(_config(data_root, tmp_path / "full", "train.epochs=2"), progress=False)
    config = _config(data_root, tmp_path / "killed", "train.epochs=2")
    original, calls = ForecastLoss.forward, {"n": 0}

    def killed_in_epoch_two(self, output, batch):
        calls["n"] += torch.is_grad_enabled()  # training steps only, not validation
        if calls["n"] == 5:  # the second batch of the second epoch
            raise KeyboardInterrupt
        return original(self, output, batch)

    monkeypatch.setattr(ForecastLoss, "forward", killed_in_epoch_two)
    with pytest.raises(KeyboardInterrupt):
        train(config, progress=False)
    monkeypatch.setattr(ForecastLoss, "forward", original)
    assert read_checkpoint(tmp_path / "killed" / "last.pt")["epoch"] == 1
    resumed = train(config, resume=True, progress=False)
    assert _losses(resumed.history) == _losses(full.history)  # bit for bit, every term
    for a, b in zip(full.model.state_dict().values(), resumed.model.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    csv_rows = [_losses(read_metrics_csv(tmp_path / run / "metrics.csv")) for run in ("killed", "full")]
    assert csv_rows[0] == csv_rows[1] and len(csv_rows[0]) == 2
    print("epoch totals:", [round(r["train/total"], 4) for r in full.history])
    # a finished run extended by one epoch continues exactly too
    train(_config(data_root, tmp_path / "one", "train.epochs=1"), progress=False)
    extended = train(_config(data_root, tmp_path / "one", "train.epochs=2"), resume=True, progress=False)
    assert _losses(extended.history) == _losses(full.history)


def test_gradients_are_the_same_bit_for_bit_on_every_call_on_two_threads() -> None:
    """One seed gives one run: a training step's gradients do not depend on how the threads ran.

    The tests run on one thread (conftest); this one uses two, where an accumulation whose order
    depends on the threads (the backward pass of indexing a weight by repeated indices, as the
    contact classifier's side columns once were) changes the last bits between calls.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        torch.manual_seed(0)
        cfg = ForecasterConfig(node_dim=32, hidden=64, head_hidden=64, refiner_hidden=32, refiner_width=64,
                               bps_size=64)  # fmt: skip
        model = BimanualForecaster(cfg).train()
        loss_fn = ForecastLoss(torch.tensor(cfg.arm_index))
        batch = random_batch(16, bps_size=64, seed=1)
        grads = []
        for _ in range(4):
            torch.manual_seed(1)  # the same Gumbel noise every call
            model.zero_grad(set_to_none=True)
            loss_fn(model(batch), batch)["total"].backward()
            grads.append({n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None})
    finally:
        torch.set_num_threads(threads)
    assert len(grads[0]) == len(list(model.parameters()))
    for later in grads[1:]:
        differing = [n for n, g in later.items() if not torch.equal(g, grads[0][n])]
        assert not differing, f"gradients differ between calls: {differing}"


def test_run_folder_contents_and_best_selection(data_root: Path, tmp_path: Path) -> None:
    result = train(_config(data_root, tmp_path / "run", "train.epochs=3"), progress=False)
    out = tmp_path / "run"
    assert {p.name for p in out.iterdir()} >= {"config.yaml", "last.pt", "best.pt", "metrics.csv"}
    assert not list(out.glob(".*.tmp"))
    assert load_config(out / "config.yaml") == result.config
    vals = [row["val/total"] for row in result.history]
    best = read_checkpoint(out / "best.pt")
    assert best["epoch"] == best["best_epoch"] == 1 + vals.index(min(vals)) and best["best_val"] == min(vals)
    raw = torch.load(out / "last.pt", weights_only=True)  # plain tensors and values only
    assert raw["epoch"] == 3 and set(raw["rng"][0]) == {"torch", "cuda", "numpy", "python"}
    model, config, _ = load_checkpoint(out / "last.pt", config=result.config)
    assert config == result.config and not model.training
    for a, b in zip(model.state_dict().values(), result.model.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    header = read_metrics_csv(out / "metrics.csv")[0].keys()
    assert list(header)[:3] == ["epoch", "step", "train/reconstruction/human"] and "val/total" in header


def test_early_stopping(data_root: Path, tmp_path: Path, monkeypatch) -> None:
    worse = iter(range(100))
    monkeypatch.setattr(_Run, "_validate", lambda self: {"total": float(next(worse))})  # never improves
    config = _config(data_root, tmp_path / "run", "train.epochs=10", "train.patience=2")
    result = train(config, progress=False)
    assert result.stopped_early and len(result.history) == 3
    assert read_checkpoint(result.best_checkpoint)["epoch"] == 1
    again = train(config, resume=True, progress=False)  # a stopped run stays stopped
    assert len(again.history) == 3


def test_atomic_checkpoint_survives_a_failed_write(data_root: Path, tmp_path: Path, monkeypatch) -> None:
    result = train(_config(data_root, tmp_path / "run", "train.epochs=1"), progress=False)
    before = result.last_checkpoint.read_bytes()
    state = read_checkpoint(result.last_checkpoint)

    def broken_save(obj, handle, *args, **kwargs):
        handle.write(b"half a checkpoint")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(state, result.last_checkpoint)
    monkeypatch.undo()
    assert result.last_checkpoint.read_bytes() == before
    assert not list(result.out_dir.glob(".*.tmp"))
    load_checkpoint(result.last_checkpoint)


def test_bad_checkpoints_are_clear(data_root: Path, tmp_path: Path) -> None:
    result = train(_config(data_root, tmp_path / "run", "train.epochs=1"), progress=False)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nothing.pt")
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(result.last_checkpoint.read_bytes()[:5000])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_checkpoint(truncated)
    (tmp_path / "text.pt").write_text("not a checkpoint")
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_checkpoint(tmp_path / "text.pt")
    torch.save({"weights": torch.zeros(2)}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not an omm-pem checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")
    other = apply_overrides(result.config, ["model.hidden=24", "modules=none"])
    with pytest.raises(CheckpointError, match="model.hidden: 16 -> 24") as info:
        load_checkpoint(result.last_checkpoint, config=other)
    assert "modules: 'omm+pem' -> 'none'" in str(info.value)


def test_bad_runs_overwrite_nothing(data_root: Path, tmp_path: Path) -> None:
    config = _config(data_root, tmp_path / "run", "train.epochs=1")
    train(config, progress=False)
    files = {p.name: p.read_bytes() for p in (tmp_path / "run").iterdir()}
    with pytest.raises(ConfigError, match="already holds a run"):
        train(config, progress=False)
    with pytest.raises(CheckpointError, match=r"another config: train.lr: 0.001 -> 0.01"):
        train(apply_overrides(config, ["train.lr=1e-2", "train.epochs=2"]), resume=True, progress=False)
    with pytest.raises(ConfigError, match="data.root: .*missing does not exist"):
        train(apply_overrides(config, [f"data.root={tmp_path / 'missing'}"]), resume=True, progress=False)
    assert {p.name: p.read_bytes() for p in (tmp_path / "run").iterdir()} == files
    with pytest.raises(CheckpointError, match="does not exist; start the run without resume"):
        train(_config(data_root, tmp_path / "fresh"), resume=True, progress=False)
    with pytest.raises(ConfigError, match="data.root"):
        train(_config(tmp_path / "missing", tmp_path / "new"), progress=False)
    assert not (tmp_path / "new").exists()


def test_corrupt_last_checkpoint_stops_resume(data_root: Path, tmp_path: Path) -> None:
    config = _config(data_root, tmp_path / "run", "train.epochs=1")
    result = train(config, progress=False)
    state = read_checkpoint(result.last_checkpoint)
    result.last_checkpoint.write_bytes(result.last_checkpoint.read_bytes()[:-100])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        train(apply_overrides(config, ["train.epochs=2"]), resume=True, progress=False)
    del state["rng"], state["format"]
    save_checkpoint(state, result.last_checkpoint)
    with pytest.raises(CheckpointError, match="cannot be restored .*'rng'"):
        train(apply_overrides(config, ["train.epochs=2"]), resume=True, progress=False)


def test_rng_states_survive_a_weights_only_round_trip(tmp_path: Path) -> None:
    import random

    import numpy as np

    from omm_pem.checkpoint import capture_rng_state, restore_rng_state

    torch.manual_seed(3), np.random.seed(3), random.seed(3)
    np.random.normal()  # leaves a cached Gaussian in numpy's state
    torch.save({"rng": capture_rng_state()}, tmp_path / "rng.pt")
    first = (torch.rand(3), np.random.normal(size=3), np.random.normal(), random.random(), random.gauss(0, 1))
    restore_rng_state(torch.load(tmp_path / "rng.pt", weights_only=True)["rng"])
    again = (torch.rand(3), np.random.normal(size=3), np.random.normal(), random.random(), random.gauss(0, 1))
    assert torch.equal(first[0], again[0]) and np.array_equal(first[1], again[1]) and first[2:] == again[2:]


def test_overfits_a_fixed_batch() -> None:
    torch.manual_seed(0)
    cfg = ForecasterConfig(num_joints=53, fingers=0, num_objects=3, bps_size=8, observed=3, future=3,
                           node_dim=32, hidden=64, head_hidden=64, refiner_hidden=32, refiner_width=64)  # fmt: skip
    batch = random_batch(4, fingers=0, num_objects=3, bps_size=8, observed=3, future=3, min_objects=2, seed=1)
    model, loss_fn = BimanualForecaster(cfg), ForecastLoss(torch.tensor(cfg.arm_index))
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(80):
        total = loss_fn(model(batch), batch)["total"]
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
        losses.append(total.item())
    print(f"overfit: loss {losses[0]:.2f} -> {losses[-1]:.3f} ({100 * (1 - losses[-1] / losses[0]):.1f}% lower)")
    assert losses[-1] < 0.1 * losses[0]


def test_non_finite_loss_stops_and_keeps_the_last_good_epoch(data_root: Path, tmp_path: Path, monkeypatch) -> None:
    original, calls = ForecastLoss.forward, {"n": 0}

    def poisoned(self, output, batch):
        terms = original(self, output, batch)
        calls["n"] += torch.is_grad_enabled()
        if calls["n"] > 3:  # the whole second epoch
            terms["forecast/human"] = terms["forecast/human"] * float("nan")
        return terms

    monkeypatch.setattr(ForecastLoss, "forward", poisoned)
    with pytest.raises(FloatingPointError, match=r"\['train/forecast/human'\] became non-finite in epoch 2"):
        train(_config(data_root, tmp_path / "run", "train.epochs=2"), progress=False)
    assert read_checkpoint(tmp_path / "run" / "last.pt")["epoch"] == 1


def test_progress_bars_and_tensorboard(data_root: Path, tmp_path: Path, monkeypatch, capsys) -> None:
    import sys
    import types

    scalars = []

    class Writer:  # stands in for torch.utils.tensorboard.SummaryWriter
        def __init__(self, log_dir):
            self.log_dir = log_dir

        def add_scalar(self, tag, value, step):
            scalars.append((tag, value, step))

        def flush(self):
            pass

        def close(self):
            scalars.append(("closed", 0.0, 0))

    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", types.SimpleNamespace(SummaryWriter=Writer))
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    train(_config(data_root, tmp_path / "run", "train.epochs=1"), progress=True)
    assert "epoch 1/1 step 3: train" in capsys.readouterr().err
    tags = {tag for tag, _, _ in scalars}
    assert {"step/total", "epoch/train/total", "epoch/val/total", "closed"} <= tags
    assert [step for tag, _, step in scalars if tag == "step/total"] == [1, 2, 3]


def test_tensorboard_events_written(data_root: Path, tmp_path: Path) -> None:
    pytest.importorskip("torch.utils.tensorboard")
    train(_config(data_root, tmp_path / "run", "train.epochs=1"), progress=False)
    assert list((tmp_path / "run" / "tensorboard").glob("events.*"))


def test_checkpoint_from_before_a_config_key_resumes_and_loads(data_root: Path, tmp_path: Path) -> None:
    """A key added to the config after a run was saved takes its default; it is not a difference."""
    config = _config(data_root, tmp_path / "old", "train.epochs=1")
    train(config, progress=False)
    last = tmp_path / "old" / "last.pt"
    state = read_checkpoint(last)
    del state["config"]["data"]["cache_dir"], state["config"]["model"]["pack_objects"]  # an older release's file
    torch.save(state, last)
    resumed = train(_config(data_root, tmp_path / "old", "train.epochs=2"), resume=True, progress=False)
    assert [row["epoch"] for row in resumed.history] == [1, 2]
    model, _, _ = load_checkpoint(last, config=config)
    assert model.config.pack_objects


def test_allocator_setting_is_applied_and_resumable(data_root: Path, tmp_path: Path, monkeypatch) -> None:
    calls: list[float] = []
    monkeypatch.setattr("omm_pem.train.map_large_blocks", lambda mb: calls.append(mb) or False)  # as without glibc
    config = _config(data_root, tmp_path / "run", "train.epochs=1", "train.malloc_mmap_threshold_mb=4")
    with pytest.warns(UserWarning, match="train.malloc_mmap_threshold_mb: not applied"):
        train(config, progress=False)
    assert calls == [4]
    # the setting changes no result, so a run resumes with another one
    monkeypatch.setattr("omm_pem.train.map_large_blocks", lambda mb: calls.append(mb) or True)
    again = train(_config(data_root, tmp_path / "run", "train.epochs=2", "train.malloc_mmap_threshold_mb=8"),
                  resume=True, progress=False)
    assert calls == [4, 8] and len(again.history) == 2
