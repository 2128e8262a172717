"""The three backbones: parameter budgets, shapes at other sizes, masking, recurrences, the DCT, Mod's parts."""

from __future__ import annotations

from unittest import mock

import numpy as np
import pytest
import scipy.fft
import torch
from omm_pem.adapters import BACKBONES, CAHMP, MTGCN, Mod, build_backbone, check_backbone
from omm_pem.adapters.mod import EdgeMLP
from omm_pem.adapters.mtgcn import dct_matrix

from omm_pem.data.random_batch import random_batch
from omm_pem.losses import ForecastLoss
from omm_pem.model.config import ForecasterConfig
from omm_pem.skeleton import Skeleton

SMALL = dict(hidden=16, head_hidden=8, refiner_hidden=8, refiner_width=8, node_dim=8)


def small_config(**overrides) -> ForecasterConfig:
    sizes = dict(num_objects=4, bps_size=8, observed=4, future=3, **SMALL)
    sizes.update(overrides)
    return ForecasterConfig(**sizes)


def batch_for(cfg: ForecasterConfig, batch_size: int = 4, seed: int = 0):
    return random_batch(
        batch_size, num_joints=cfg.num_joints, dims=cfg.dims, fingers=cfg.fingers, num_objects=cfg.num_objects,
        markers=cfg.markers, num_classes=cfg.num_classes, bps_size=cfg.bps_size, observed=cfg.observed,
        future=cfg.future, arm_index=torch.tensor(cfg.arm_index), seed=seed,
    )  # fmt: skip


def count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


@pytest.mark.parametrize("name", sorted(BACKBONES))
def test_default_parameter_count_is_three_million(name):
    """Acceptance: each backbone's default is within ±10 % of 3.0 M at KIT MoCap sizes."""
    cfg = ForecasterConfig()
    plain = count(BACKBONES[name](cfg))
    with_modules = build_backbone(name, "omm+pem", cfg).num_parameters()
    print(f"{name}: {plain:,} parameters; with OMM + PEM {with_modules:,} (+{with_modules - plain:,})")
    assert 2.7e6 <= plain <= 3.3e6
    assert with_modules > plain


@pytest.mark.parametrize("name", sorted(BACKBONES))
@pytest.mark.parametrize(
    "sizes",
    [dict(fingers=0), dict(markers=1), dict(num_joints=15, dims=2, fingers=0, markers=1,
                                            arm_index=Skeleton.bimacs().arm_index.tolist())],
    ids=["no-fingers", "centroids", "bimacs-2d"],
)  # fmt: skip
def test_protocol_holds_at_other_sizes(name, sizes):
    cfg = small_config(**sizes)
    backbone = BACKBONES[name](cfg, features=True)
    check_backbone(backbone, cfg, need_features=True)  # raises on any mis-shaped output
    model = build_backbone(name, "omm+pem", cfg).eval()
    out = model(batch_for(cfg))
    assert out.forecast.human.shape == (4, cfg.future, cfg.num_joints, cfg.dims)
    assert (out.forecast.fingers is None) == (cfg.fingers == 0)


@pytest.mark.parametrize("name", sorted(BACKBONES))
def test_padded_slots_do_not_change_real_entities(name):
    """Garbage in padded object slots leaves every real output unchanged (evaluation mode)."""
    cfg = small_config()
    torch.manual_seed(0)
    backbone = BACKBONES[name](cfg, features=True).eval()
    batch = batch_for(cfg, seed=2)
    assert (~batch.object_mask).any()
    noisy = batch.to("cpu")
    pad = ~batch.object_mask  # (B, N)
    for field in ("observed_objects", "objects"):
        value = getattr(noisy, field).clone()
        value[pad[:, None].expand(-1, value.shape[1], -1)] = 1e3
        setattr(noisy, field, value)
    noisy.object_labels = torch.where(pad[..., None], 1.0, noisy.object_labels)
    with torch.no_grad(), mock.patch("torch.randn_like", torch.zeros_like):  # Mod: z = μ
        a, b = backbone.reconstruct(batch), backbone.reconstruct(noisy)
    real = batch.object_mask[:, None, :, None, None].expand_as(a.objects)
    torch.testing.assert_close(a.human, b.human)
    torch.testing.assert_close(a.objects[real], b.objects[real])
    torch.testing.assert_close(a.features[:, :, -1], b.features[:, :, -1])


@pytest.mark.parametrize("name", ["cahmp", "mod"])
def test_step_continues_the_encoding(name):
    """Encoding T1 frames then stepping one frame equals encoding the T1 + 1 frames at once."""
    cfg = small_config()
    torch.manual_seed(0)
    backbone = BACKBONES[name](cfg, features=True).eval()
    batch = batch_for(cfg, seed=1)
    T1 = cfg.observed
    frames = [batch.human[:, : T1 + 1], batch.fingers[:, : T1 + 1], batch.objects[:, : T1 + 1]]
    with torch.no_grad(), mock.patch("torch.randn_like", torch.zeros_like):
        whole, _ = backbone.start(batch, *frames)
        _, state = backbone.start(batch, *(f[:, :T1] for f in frames))
        stepped, _ = backbone.step(state, *(f[:, T1] for f in frames))
    for field in ("objects", "human", "fingers", "features"):
        torch.testing.assert_close(getattr(stepped, field), getattr(whole, field), rtol=1e-4, atol=1e-4)


def test_dct_is_orthonormal_and_matches_scipy():
    d = dct_matrix(30).double()
    torch.testing.assert_close(d @ d.T, torch.eye(30, dtype=torch.float64), atol=1e-6, rtol=0)
    x = np.random.default_rng(0).standard_normal(30)
    np.testing.assert_allclose(d.numpy() @ x, scipy.fft.dct(x, norm="ortho"), atol=1e-5)


def test_mtgcn_prediction_reads_the_past_it_is_given():
    """0:2 forecasts from the reconstruction, 0:2* from the true past: the same branch, other inputs."""
    cfg = small_config()
    torch.manual_seed(0)
    backbone = MTGCN(cfg, features=True).eval()
    batch = batch_for(cfg)
    with torch.no_grad():
        rec = backbone.reconstruct(batch)
        from_rec, _ = backbone.start(batch, rec.human, rec.fingers, rec.objects)
        from_truth, _ = backbone.start(batch, batch.past("human"), batch.past("fingers"), batch.past("objects"))
        again, _ = backbone.start(batch, rec.human, rec.fingers, rec.objects)
    assert from_rec.objects.shape == (4, cfg.future, cfg.num_objects, cfg.markers, cfg.dims)
    assert not torch.equal(from_rec.human, from_truth.human)
    assert torch.equal(from_rec.human, again.human)  # one-shot and deterministic in evaluation
    assert rec.memory is None


def test_mod_hands_default_to_the_kit_hand_markers():
    backbone = Mod(ForecasterConfig(hidden=16))
    assert torch.equal(backbone.hand_index, Skeleton.kit_mmm().hand_index)
    assert len(backbone.body_index) == 53 - 10


def test_edge_mlp_single_layer_shortcut_equals_the_pairwise_max():
    torch.manual_seed(0)
    edge = EdgeMLP(6, 5, layers=1)
    x = torch.randn(3, 7, 6)
    mask = torch.tensor([[1, 1, 1, 0, 1, 0, 0], [1, 0, 0, 0, 0, 0, 0], [1] * 7], dtype=torch.bool)
    h = torch.relu(edge.centre(x)[:, :, None] + edge.neighbour(x)[:, None])  # (B, E_i, E_j, W)
    valid = mask[:, None, :] & ~torch.eye(7, dtype=torch.bool)
    ref = h.masked_fill(~valid[..., None], float("-inf")).amax(2)
    ref = torch.where((valid.any(-1) & mask)[..., None], ref, 0.0)
    torch.testing.assert_close(edge(x, mask), ref)
    assert (edge(x, mask)[1] == 0).all()  # a lone node has no neighbour: zero message


def test_mod_kl_trains_the_prior():
    """The KL term reaches the prior net, whose only gradient it is."""
    cfg = small_config()
    torch.manual_seed(0)
    model = build_backbone("mod", "none", cfg).train()
    batch = batch_for(cfg)
    ForecastLoss(torch.tensor(cfg.arm_index))(model(batch), batch)["total"].backward()
    grad = model.backbone.prior_head.weight.grad
    assert grad is not None and grad.abs().sum() > 0


@pytest.mark.parametrize("name", sorted(BACKBONES))
def test_a_few_steps_lower_the_loss(name):
    cfg = small_config()
    torch.manual_seed(0)
    model = build_backbone(name, "omm+pem", cfg)
    batch = batch_for(cfg, batch_size=8, seed=3)
    loss_fn = ForecastLoss(torch.tensor(cfg.arm_index))
    optimiser = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(12):
        optimiser.zero_grad()
        loss = loss_fn(model(batch), batch)["total"]
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    assert np.isfinite(losses).all()
    assert min(losses[-3:]) < losses[0]


def test_backbone_attributes():
    assert MTGCN.autoregressive is False and CAHMP.autoregressive and Mod.autoregressive
    assert Mod.samples == 16 and CAHMP.teacher_forcing == Mod.teacher_forcing == 0.6


def test_mod_takes_z_from_the_posterior_only_where_fed_true_frames():
    """As released: teacher-forced windows decode with the posterior's z, the others with the prior's."""
    cfg = small_config()
    torch.manual_seed(0)
    backbone = Mod(cfg).train()
    with torch.no_grad():  # prior z ≈ -5, posterior z ≈ +5, both with negligible variance
        for head, mean in ((backbone.prior_head, -5.0), (backbone.posterior_head, 5.0)):
            head.weight.zero_()
            head.bias[: backbone.latent] = mean
            head.bias[backbone.latent :] = -40.0
    seen = []
    hook = backbone.decoder.register_forward_pre_hook(lambda m, args: seen.append(args[2][..., : backbone.latent]))
    batch = batch_for(cfg, batch_size=2)
    past = [batch.past(name) for name in ("human", "fingers", "objects")]
    past[0] = past[0].clone()
    past[0][1] += 1.0  # window 1 is fed a prediction, window 0 the truth
    _, state = backbone.start(batch, *past)
    frame = [batch.future(name)[:, 0].clone() for name in ("human", "fingers", "objects")]
    frame[0][0] += 1.0  # now window 0 is fed a prediction, window 1 the truth
    backbone.step(state, *frame)
    hook.remove()
    z_start, z_step = seen
    assert (z_start[0] > 4).all() and (z_start[1] < -4).all()
    assert (z_step[0] < -4).all() and (z_step[1] > 4).all()


def test_mod_initial_states_stay_in_the_gru_range():
    cfg = small_config()
    torch.manual_seed(0)
    backbone = Mod(cfg).eval()
    states = []
    for gru in (backbone.body, backbone.decoder.gru, backbone.fingers["gru"][0]):
        gru.register_forward_pre_hook(lambda m, args: states.append(args[1]))
    batch = batch_for(cfg)
    with torch.no_grad():  # positions of metres in centimetre units
        backbone.start(batch, batch.past("human") * 10, batch.past("fingers"), batch.past("objects") * 10)
    assert len(states) == 3 and all(s.abs().max() <= 1 for s in states)
