"""The reference two-stage model: size, switches, teacher forcing, exact stillness, overfitting."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from aten_calls import AtenCalls

from omm_pem import BimanualForecaster, ForecasterConfig, ForecastLoss, Skeleton
from omm_pem.data.random_batch import random_batch

TINY = dict(num_objects=4, bps_size=8, observed=3, future=4, node_dim=16, hidden=16, head_hidden=16,
            refiner_hidden=16, refiner_width=16)


def tiny(**kw):
    return ForecasterConfig(**{**TINY, **kw})


def tiny_batch(cfg, B=3, seed=0):
    return random_batch(B, num_objects=cfg.num_objects, bps_size=cfg.bps_size, observed=cfg.observed,
                        future=cfg.future, fingers=cfg.fingers, seed=seed)


def test_parameter_count_at_kit_mocap_sizes():
    model = BimanualForecaster(ForecasterConfig())
    count = model.num_parameters()
    print(f"reference model at KIT MoCap sizes: {count:,} parameters")
    assert abs(count - 3.0e6) / 3.0e6 <= 0.10


def test_output_shapes_and_sides():
    cfg = tiny()
    batch = tiny_batch(cfg)
    out = BimanualForecaster(cfg).eval()(batch)
    rec, fc = out.reconstruction, out.forecast
    assert rec.human.shape == (3, 3, 53, 3) and rec.objects.shape == (3, 3, 4, 4, 3)
    assert fc.human.shape == (3, 4, 53, 3) and fc.fingers.shape == (3, 4, 2, 19)
    assert torch.equal(rec.sides[:, 0], batch.side) and fc.sides.tolist() == [[0, 1]] * 3
    assert rec.beta.shape == (3, 3, 1, 5) and fc.beta.shape == (3, 4, 2, 5)


def test_reconstruction_keeps_the_observed_joints_outside_the_masked_arm():
    cfg = tiny()
    batch = tiny_batch(cfg)
    rec = BimanualForecaster(cfg).eval()(batch).reconstruction
    arms = Skeleton.kit_mmm().arm_index
    for b in range(3):
        keep = torch.ones(53, dtype=torch.bool)
        keep[arms[batch.side[b]]] = False
        assert torch.equal(rec.human[b][:, keep], batch.observed_human[b][:, keep])


def test_teacher_forced_batched_decoding_equals_stepping():
    cfg = tiny()
    model = BimanualForecaster(cfg).eval()
    batch = tiny_batch(cfg)
    h, f, x = batch.past("human"), batch.past("fingers"), batch.past("objects")
    fast = model.forecast(batch, h, f, x, teacher_forcing=True, batched=True)
    slow = model.forecast(batch, h, f, x, teacher_forcing=True, batched=False)
    for name in ("human", "objects", "alpha", "beta"):
        torch.testing.assert_close(getattr(fast, name), getattr(slow, name), rtol=1e-4, atol=1e-4)


def test_eval_rollout_keeps_gated_objects_bitwise_still():
    cfg = tiny(future=20)
    model = BimanualForecaster(cfg).eval()
    batch = tiny_batch(cfg, B=4, seed=3)
    with torch.no_grad():
        model.fc_heads.omm.classifier[-1].bias.fill_(-0.5)
        out = model(batch, past="ground_truth")
    fc = out.forecast
    still = (fc.alpha == 0).all(1) & batch.object_mask  # (B, N): gated at every step
    assert still.any()
    start = batch.past("objects")[:, -1]
    assert torch.equal(fc.objects[still.unsqueeze(1).expand(-1, 20, -1)],
                       start.unsqueeze(1).expand(-1, 20, -1, -1, -1)[still.unsqueeze(1).expand(-1, 20, -1)])


def test_ground_truth_labels_drive_the_modules():
    cfg = tiny()
    batch = tiny_batch(cfg)
    out = BimanualForecaster(cfg).eval()(batch, ground_truth_labels=True)
    real = batch.object_mask[:, None].expand_as(out.forecast.alpha)
    assert torch.equal(out.forecast.alpha[real], batch.future("motion").float()[real])
    assert torch.equal(out.forecast.contact_prediction(), batch.future("contact"))
    masked = torch.gather(batch.past("contact"), 2, batch.side.view(-1, 1, 1).expand(-1, cfg.observed, 1))
    assert torch.equal(out.reconstruction.contact_prediction(), masked)
    still = ~batch.future("motion") & real
    start = batch.past("objects")[:, -1:].expand_as(out.forecast.objects)
    assert torch.equal(out.forecast.objects[still], start[still])


def test_ground_truth_past_is_what_the_forecast_reads():
    cfg = tiny()
    model = BimanualForecaster(cfg).eval()
    batch = tiny_batch(cfg)
    gt = model(batch, past="ground_truth").forecast
    direct = model.forecast(batch, batch.past("human"), batch.past("fingers"), batch.past("objects"))
    assert torch.equal(gt.human, direct.human)
    own = model(batch).forecast
    assert not torch.equal(own.human, gt.human)


def test_ablation_and_bimanual_input_switches():
    cfg = tiny(use_modules=False)
    out = BimanualForecaster(cfg).eval()(tiny_batch(cfg))
    assert out.forecast.alpha is None and out.forecast.beta is None
    assert BimanualForecaster(cfg).num_parameters() < BimanualForecaster(tiny()).num_parameters()
    bim = BimanualForecaster(tiny(bimanual_input=True)).eval()
    out = bim(tiny_batch(tiny()))
    assert out.reconstruction is None and out.forecast.human.shape[1] == 4


@pytest.mark.parametrize("use_modules", [True, False])
def test_training_on_a_fixed_tiny_batch_drives_the_loss_down(use_modules):
    torch.manual_seed(0)
    cfg = tiny(use_modules=use_modules)
    model, loss_fn = BimanualForecaster(cfg).train(), ForecastLoss(Skeleton.kit_mmm().arm_index)
    batch = tiny_batch(cfg, B=4, seed=1)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(200):
        loss = loss_fn(model(batch), batch)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    print(f"use_modules={use_modules}: loss {losses[0]:.3f} -> {losses[-1]:.4f}")
    assert losses[-1] < 0.1 * losses[0]


def test_config_round_trip_and_mismatched_batch():
    cfg = tiny()
    assert ForecasterConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown keys"):
        ForecasterConfig.from_dict({**cfg.to_dict(), "hiden": 3})
    model = BimanualForecaster(cfg)
    bad = tiny_batch(dataclasses.replace(cfg, num_objects=5))
    with pytest.raises(ValueError, match="num_objects is 5"):
        model(bad)
    with pytest.raises(ValueError, match="past"):
        model(tiny_batch(cfg), past="future")


def test_memory_switches_give_the_same_training_step():
    """``recompute_gru``, ``recompute_refiner`` and ``lean_refiner`` trade memory for time only:
    one training step gives the same loss, gradients and BatchNorm statistics as the plain model
    (the Gumbel noise drawn from the same seed)."""
    cfg = tiny()
    batch = tiny_batch(cfg, B=4)
    arm_index = torch.tensor(cfg.arm_index)
    results = []
    for lean in (False, True):
        torch.manual_seed(0)
        switches = {"recompute_gru": lean, "recompute_refiner": lean, "lean_refiner": lean}
        model = BimanualForecaster(dataclasses.replace(cfg, **switches)).train()
        torch.manual_seed(1)
        loss = ForecastLoss(arm_index)(model(batch), batch)["total"]
        loss.backward()
        results.append((loss.detach(), {n: p.grad for n, p in model.named_parameters()}, dict(model.named_buffers())))
    (loss, grads, buffers), (lean_loss, lean_grads, lean_buffers) = results
    torch.testing.assert_close(lean_loss, loss)
    assert lean_grads.keys() == grads.keys()
    for name in grads:
        torch.testing.assert_close(lean_grads[name], grads[name], rtol=1e-4, atol=1e-6, msg=name)
    for name in buffers:
        torch.testing.assert_close(lean_buffers[name], buffers[name], msg=name)


@pytest.mark.parametrize("mode", ["no_grad", "inference_mode"])
def test_an_eval_rollout_takes_the_refiners_bps_products_once(mode):
    """Φ's products with the BPS are the same at every rollout step: the forecast takes them once
    (``bps_products``), under ``no_grad`` and under ``inference_mode`` alike, and forecasts what Φ
    computed from the BPS at every step forecasts (its folding off: the plain path)."""
    cfg = tiny(future=6)
    model = BimanualForecaster(cfg).eval()
    batch = tiny_batch(cfg, B=2, seed=4)
    refiner = model.fc_heads.pem.refiner
    calls = []
    take = refiner._table_products
    refiner._table_products = lambda *a: calls.append(a[0].shape) or take(*a)
    context = torch.no_grad() if mode == "no_grad" else torch.inference_mode()
    with context:
        out = model(batch).forecast
        refiner.fold_in_eval = False
        want = model(batch).forecast
    assert calls == [(2 * cfg.num_objects, cfg.bps_size)]  # one table of every window's objects
    for name in ("human", "objects", "fingers"):
        torch.testing.assert_close(getattr(out, name), getattr(want, name), rtol=1e-5, atol=1e-4)


def test_the_heads_features_get_one_gradient_without_zero_padded_slices():
    """The heads read g (R, N+1, H) as the objects' rows and the human's row: its gradient is put
    together by one cat of theirs, not by padding each with zeros to g's shape and adding the two."""
    cfg = tiny()
    batch = tiny_batch(cfg, B=4)
    model = BimanualForecaster(cfg).train()
    shapes = []
    for heads in (model.rec_heads, model.fc_heads):
        heads.register_forward_pre_hook(lambda module, args: shapes.append(tuple(args[0].shape)))
    loss = ForecastLoss(torch.tensor(cfg.arm_index))(model(batch), batch)["total"]
    with AtenCalls() as calls:
        loss.backward()
    padding = (torch.ops.aten.select_backward.default, torch.ops.aten.slice_backward.default)
    padded = [tuple(c.out.shape) for c in calls.seen if c.func in padding]
    assert shapes and all(len(s) == 3 and s[1] == cfg.num_objects + 1 for s in shapes)
    assert not set(padded) & set(shapes), (padded, shapes)
