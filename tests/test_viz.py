"""The GIF viewer: frame count, tracks in millimetres, contact bars, bodies in 2-D and 3-D, comparisons, errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from omm_pem.data.random_batch import random_batch
from omm_pem.forecast import NOT_CLASSIFIED
from omm_pem.model import BimanualForecaster, ForecasterConfig
from omm_pem.skeleton import Skeleton
from omm_pem.viz import _contact_image, render_comparison_gif, render_gif, window_tracks

Image = pytest.importorskip("PIL.Image")
pytest.importorskip("matplotlib")

T1, T2, N = 3, 4, 3


def _model(use_modules: bool = True, bimanual_input: bool = False, **sizes) -> BimanualForecaster:
    torch.manual_seed(0)
    sizes = {"num_joints": 53, "fingers": 0, "num_objects": N, "bps_size": 8, **sizes}
    cfg = ForecasterConfig(observed=T1, future=T2, node_dim=8, hidden=8, head_hidden=8, refiner_hidden=8,
                           refiner_width=8, use_modules=use_modules, bimanual_input=bimanual_input,
                           **sizes)  # fmt: skip
    return BimanualForecaster(cfg).eval()


def _run(model: BimanualForecaster, batch):
    with torch.no_grad():
        return model(batch)


@pytest.fixture(scope="module")
def batch():
    return random_batch(2, num_objects=N, bps_size=8, fingers=0, observed=T1, future=T2, seed=3)


@pytest.mark.parametrize("kind", ["full", "ablation", "bimanual"])
def test_gif_has_one_frame_per_step(tmp_path, batch, kind):
    model = {"full": _model(), "ablation": _model(use_modules=False), "bimanual": _model(bimanual_input=True)}[kind]
    path = render_gif(batch, _run(model, batch), tmp_path / "w.gif", index=1, fps=4, title=kind)
    with Image.open(path) as gif:
        assert gif.n_frames == T1 + T2
        assert gif.info["duration"] == 250
        sizes = set()
        for k in range(gif.n_frames):
            gif.seek(k)
            sizes.add(gif.size)
        assert len(sizes) == 1
    assert not list(tmp_path.glob(".*.tmp"))  # the temporary file was renamed, not left behind


def test_tracks_are_millimetres_and_real_objects_only(batch):
    out = _run(_model(), batch)
    tracks = window_tracks(batch, out, index=0)
    real = batch.object_mask[0].numpy()
    assert tracks["true_objects"].shape == (T1 + T2, int(real.sum()), 4, 3)
    np.testing.assert_allclose(tracks["true_human"], batch.human[0].double().numpy() * batch.unit_mm)
    np.testing.assert_allclose(tracks["pred_human"][T1:], out.forecast.human[0].double().numpy() * 10.0)
    side = int(batch.side[0])
    # the reconstruction classifies only the masked hand; the forecast both
    assert (tracks["pred_contact"][:T1, 1 - side] == NOT_CLASSIFIED).all()
    assert (tracks["pred_contact"][:T1, side] >= -1).all() and (tracks["pred_contact"][T1:] >= -1).all()
    assert set(np.unique(tracks["true_contact"])) <= set(range(-1, int(real.sum())))


def test_ablation_has_no_predicted_contact(batch):
    tracks = window_tracks(batch, _run(_model(use_modules=False), batch), index=0)
    assert (tracks["pred_contact"] == NOT_CLASSIFIED).all()


def test_contact_bar_colours():
    colours = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    true_c = np.array([[0, -1], [1, -1]])
    pred_c = np.array([[NOT_CLASSIFIED, 1], [0, -1]])
    image = _contact_image([true_c, pred_c], colours)  # rows: left true, left pred, right true, right pred
    assert image.shape == (4, 2, 3)
    np.testing.assert_array_equal(image[0, 0], colours[0])
    np.testing.assert_array_equal(image[0, 1], colours[1])
    np.testing.assert_array_equal(image[1, 0], [1.0, 1.0, 1.0])  # not classified: white
    np.testing.assert_array_equal(image[3, 0], colours[1])
    assert image[2, 0, 0] == image[2, 0, 1] == image[2, 0, 2] < 1.0  # no contact: grey


def test_image_keypoint_body(tmp_path):
    skel = Skeleton.bimacs()
    b = random_batch(1, num_joints=15, dims=2, fingers=0, num_objects=N, markers=1, bps_size=8,
                     observed=T1, future=T2, arm_index=skel.arm_index, seed=1)  # fmt: skip
    model = _model(num_joints=15, dims=2, markers=1, arm_index=skel.arm_index.tolist())
    path = render_gif(b, _run(model, b), tmp_path / "b.gif", skeleton=skel)
    with Image.open(path) as gif:
        assert gif.n_frames == T1 + T2


def test_errors_leave_earlier_file(tmp_path, batch):
    out = _run(_model(), batch)
    path = tmp_path / "keep.gif"
    path.write_bytes(b"earlier")
    with pytest.raises(ValueError, match="index"):
        render_gif(batch, out, path, index=5)
    with pytest.raises(ValueError, match="fps"):
        render_gif(batch, out, path, fps=0)
    with pytest.raises(ValueError, match="skeleton"):
        render_gif(batch, out, path, skeleton=Skeleton.bimacs())
    assert path.read_bytes() == b"earlier"


def _frames(path) -> list[np.ndarray]:
    with Image.open(path) as gif:
        frames = []
        for k in range(gif.n_frames):
            gif.seek(k)
            frames.append(np.asarray(gif.convert("RGB")))
    return frames


def test_comparison_gif_has_a_panel_per_model(tmp_path, batch):
    ours, ablation = _run(_model(), batch), _run(_model(use_modules=False), batch)
    single = _frames(render_gif(batch, ours, tmp_path / "one.gif", dpi=40))
    both = _frames(render_comparison_gif(batch, {"ours": ours, "w/o OMM + PEM": ablation}, tmp_path / "two.gif",
                                         dpi=40))  # fmt: skip
    assert len(both) == len(single) == T1 + T2
    assert both[0].shape[1] * 2 == single[0].shape[1] * 3  # ground truth + two models against ground truth + one
    # the two model panels draw different predictions: the middle and right thirds of the panel row differ
    third = both[0].shape[1] // 3
    top = slice(0, both[0].shape[0] // 2)
    assert any((f[top, third : 2 * third] != f[top, 2 * third : 3 * third]).any() for f in both)


def test_comparison_contact_bars_stack_every_source():
    colours = np.array([[1.0, 0, 0]])
    true_c, a, b = np.array([[0, -1]]), np.array([[0, 0]]), np.array([[NOT_CLASSIFIED, -1]])
    image = _contact_image([true_c, a, b], colours)  # left: true, a, b; right: true, a, b
    assert image.shape == (6, 1, 3)
    np.testing.assert_array_equal(image[:3, 0], [colours[0], colours[0], [1.0, 1.0, 1.0]])
    np.testing.assert_array_equal(image[4, 0], colours[0])
    assert image[3, 0, 0] == image[5, 0, 0] < 1.0  # no contact: grey


def test_comparison_errors(tmp_path, batch):
    ours = _run(_model(), batch)
    short = random_batch(2, num_objects=N, bps_size=8, fingers=0, observed=T1, future=T2 + 1, seed=3)
    longer = _run(BimanualForecaster(ForecasterConfig(**{**_model().config.to_dict(), "future": T2 + 1})).eval(), short)
    with pytest.raises(ValueError, match="outputs"):
        render_comparison_gif(batch, {}, tmp_path / "x.gif")
    with pytest.raises(ValueError, match="T2"):
        render_comparison_gif(batch, {"ours": ours, "other": longer}, tmp_path / "x.gif")
    assert not (tmp_path / "x.gif").exists()
