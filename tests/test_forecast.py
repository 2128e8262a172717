"""Forecast files: arrays in millimetres, contact classes and names, α, atomic writes, saved windows."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from omm_pem.data.random_batch import random_batch
from omm_pem.data.sequence import Sequence
from omm_pem.forecast import NOT_CLASSIFIED, forecast, load_window, save_window, write_forecast
from omm_pem.model import BimanualForecaster, ForecasterConfig

T1, T2, N = 3, 4, 3
NAMES = ["cup", "bowl", "whisk"]


def _model(**switches) -> BimanualForecaster:
    torch.manual_seed(0)
    cfg = ForecasterConfig(num_joints=53, fingers=0, num_objects=N, bps_size=8, observed=T1, future=T2,
                           node_dim=8, hidden=8, head_hidden=8, refiner_hidden=8, refiner_width=8,
                           **switches)  # fmt: skip
    return BimanualForecaster(cfg).train()  # forecast() must switch to evaluation and back


@pytest.fixture()
def batch():
    b = random_batch(2, num_objects=N, bps_size=8, fingers=0, observed=T1, future=T2, seed=4)
    b.meta = [{"object_names": NAMES[: int(m.sum())], "start": 1.5 + k, "table": np.full((T1 + T2, 3), 100.0 * k)}
              for k, m in enumerate(b.object_mask)]  # fmt: skip
    return b


def test_arrays_are_table_centred_millimetres(batch):
    model = _model()
    result = forecast(model, batch)
    assert model.training  # restored
    model.eval()
    with torch.no_grad():
        out = model(batch)
    human = torch.cat([out.reconstruction.human, out.forecast.human], 1).double().numpy() * 10.0
    np.testing.assert_allclose(result["human"], human)
    assert result["objects"].shape == (2, T1 + T2, N, 4, 3)
    np.testing.assert_allclose(result["human_world"][1], result["human"][1] + 100.0)
    assert (result["objects_world"][~batch.object_mask.numpy()[:, None].repeat(T1 + T2, 1)] == 0).all()
    np.testing.assert_allclose(result["times"], (np.arange(T1 + T2) - (T1 - 1)) / 10.0)
    np.testing.assert_array_equal(result["start_time"], [1.5, 2.5])
    assert np.isfinite(result["alpha"]).all() and ((result["alpha"] >= 0) & (result["alpha"] <= 1)).all()


def test_contact_classes_and_names(batch):
    result = forecast(_model(), batch)
    contact, names = result["contact"], result["contact_name"]
    for b in range(2):
        side = int(batch.side[b])
        assert (contact[b, :T1, 1 - side] == NOT_CLASSIFIED).all()  # the visible hand is observed
        assert (names[b, :T1, 1 - side] == "").all()
        real = int(batch.object_mask[b].sum())
        classified = contact[b][contact[b] != NOT_CLASSIFIED]
        assert ((classified >= -1) & (classified < real)).all()  # padded slots are never predicted
        for t, hand in np.argwhere(contact[b] >= 0):
            assert names[b, t, hand] == NAMES[contact[b, t, hand]]
        assert (names[b][contact[b] == -1] == "none").all()


def test_ablation_has_nan_alpha_and_no_contact(batch):
    result = forecast(_model(use_modules=False), batch)
    assert np.isnan(result["alpha"]).all()
    assert (result["contact"] == NOT_CLASSIFIED).all()


def test_write_forecast_npz_and_json(tmp_path, batch):
    result = forecast(_model(use_modules=False), batch)
    paths = write_forecast(result, tmp_path / "sub" / "fc.json", meta={"checkpoint": "x.pt"})
    assert sorted(p.name for p in paths.values()) == ["fc.json", "fc.npz"]
    data = json.loads(paths["json"].read_text())
    assert data["format"] == "omm-pem-forecast/1" and data["source"]["checkpoint"] == "x.pt" and data["units"] == "mm"
    assert data["alpha"][0][0][0] is None  # NaN becomes null: strict JSON
    np.testing.assert_allclose(np.array(data["human"]), result["human"], atol=6e-4)
    with np.load(paths["npz"]) as z:
        np.testing.assert_array_equal(z["contact"], result["contact"])
        assert z["contact_name"].dtype.kind == "U"
    assert not list(tmp_path.rglob(".*.tmp"))


def test_window_round_trip(tmp_path, batch):
    path = save_window(batch, tmp_path / "w.npz", index=1)
    window = load_window(path)
    assert window.batch_size == 1 and window.observed_steps == T1
    for name in ("human", "objects", "observed_human", "contact", "object_mask", "bps"):
        assert torch.equal(getattr(window, name)[0], getattr(batch, name)[1])
    np.testing.assert_array_equal(window.meta[0]["table"], batch.meta[1]["table"])
    assert forecast(_model(), window)["human"].shape == (1, T1 + T2, 53, 3)


def test_bad_window_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.npz"):
        load_window(tmp_path / "missing.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="bad.npz"):
        load_window(bad)
    other = tmp_path / "other.npz"
    np.savez(other, header=np.array(json.dumps({"format": "something"})))
    with pytest.raises(ValueError, match="format"):
        load_window(other)


def test_forecast_recording_and_window_from_a_checkpoint(tmp_path):
    from omm_pem.checkpoint import save_checkpoint
    from omm_pem.config import apply_overrides, preset
    from omm_pem.data.dataset import WindowDataset
    from omm_pem.data.sources import fit_model_config
    from omm_pem.data.synthetic import generate_sequence
    from omm_pem.forecast import forecast_recording, forecast_window, window_from_recording
    from omm_pem.model.registry import build_model

    recording = generate_sequence("Cut", seed=3, subject=0, take=0).save(tmp_path / "rec.npz")
    config = apply_overrides(preset("tiny"), ["data.window.max_distractors=0"])
    config = fit_model_config(config, WindowDataset([Sequence.load(recording)], config.data.window, train=False))
    torch.manual_seed(0)
    model = build_model(config)
    ckpt = save_checkpoint({"model": model.state_dict(), "config": config.to_dict(), "epoch": 0, "step": 0},
                           tmp_path / "model.pt")  # fmt: skip
    paths = forecast_recording(ckpt, recording, 2.0, "right", tmp_path / "a")
    data = json.loads(paths["json"].read_text())
    assert data["source"]["recording"] == str(recording) and data["source"]["start_time"] == 2.0 and data["side"] == [1]
    window = window_from_recording(config, recording, 2.0, "right")
    assert window.meta[0]["start_frame"] == 20 and int(window.side[0]) == 1
    paths = forecast_window(ckpt, save_window(window, tmp_path / "w.npz"), tmp_path / "b")
    with np.load(tmp_path / "a.npz") as a, np.load(paths["npz"]) as b:
        np.testing.assert_allclose(a["human"], b["human"], atol=1e-4)
        np.testing.assert_allclose(a["objects_world"], b["objects_world"], atol=1e-4)
    with pytest.raises(ValueError, match="side"):
        window_from_recording(config, recording, 2.0, "up")
    with pytest.raises(ValueError, match="start_time"):
        window_from_recording(config, recording, 1e4, "left")
    with pytest.raises(ValueError, match="suffix"):
        window_from_recording(config, paths["json"], 0.0, "left")
