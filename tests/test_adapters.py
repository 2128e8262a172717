"""The adapter: protocol errors at wrap time, exact stillness of gated objects, module variants, losses."""

from __future__ import annotations

from dataclasses import replace

import omm_pem.adapters as adapters
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from omm_pem.adapters import (
    BACKBONES,
    BackboneError,
    BackboneOutput,
    attach_loss,
    build_backbone,
    check_backbone,
    wrap,
)
from omm_pem.adapters.base import mean_of_runs
from torch import nn

from omm_pem.data.random_batch import random_batch
from omm_pem.evaluate import evaluate
from omm_pem.losses import ForecastLoss
from omm_pem.model.config import ForecasterConfig
from omm_pem.model.output import StageOutput
from omm_pem.skeleton import Skeleton

CFG = ForecasterConfig(num_objects=4, bps_size=8, observed=4, future=5, hidden=16, head_hidden=8,
                       refiner_hidden=8, refiner_width=8, node_dim=8)  # fmt: skip


def batch(batch_size: int = 4, seed: int = 0):
    return random_batch(batch_size, num_objects=4, bps_size=8, observed=4, future=5, seed=seed)


class Stub(nn.Module):
    """A one-shot backbone whose outputs a test can break; zeros otherwise."""

    autoregressive = False
    feature_dim = 3

    def __init__(self, **broken):
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(()))
        self.broken = broken

    def start(self, batch, human, fingers, objects, memory=None):
        B, T, N = batch.batch_size, batch.future_steps, batch.num_objects
        out = BackboneOutput(
            objects=objects.new_zeros(B, T, N, 4, 3) + self.weight, human=human.new_zeros(B, T, 53, 3),
            fingers=human.new_zeros(B, T, 2, 19), features=human.new_zeros(B, T, N + 1, 3),
        )  # fmt: skip
        for name, value in self.broken.items():
            setattr(out, name, value(out) if callable(value) else value)
        return out, None


class Remembering(Stub):
    """Hands a marker from reconstruct to start through ``memory``."""

    def __init__(self):
        super().__init__()
        self.seen = []

    def reconstruct(self, batch):
        B, T, N = batch.batch_size, batch.observed_steps, batch.num_objects
        z = batch.human.new_zeros
        return BackboneOutput(objects=z(B, T, N, 4, 3), human=z(B, T, 53, 3), fingers=z(B, T, 2, 19),
                              features=z(B, T, N + 1, 3), memory="from reconstruct")  # fmt: skip

    def start(self, batch, human, fingers, objects, memory=None):
        self.seen.append(memory)
        return super().start(batch, human, fingers, objects, memory)


def test_memory_reaches_start_only_from_the_reconstruction():
    model = wrap(Remembering(), "omm+pem", CFG).eval()
    model.backbone.seen.clear()
    with torch.no_grad():
        model(batch())
        model(batch(), past="ground_truth")
    assert model.backbone.seen == ["from reconstruct", None]


def test_stub_wraps():
    model = wrap(Stub(), "omm+pem", CFG)
    assert model(batch()).reconstruction is None  # no reconstruct(): forecasting from ȳ, x̄


@pytest.mark.parametrize(
    ("broken", "message"),
    [
        (dict(features=None), r"features: missing \(None\); expected .*\(B, T, N\+1, F\)"),
        (dict(features=lambda o: o.features[:, :, :-1]), r"features: expected shape \(2, 5, 5, 3\).*objects first, human last.*got \(2, 5, 4, 3\)"),  # noqa: E501
        (dict(objects=lambda o: o.objects[:, :, :3]), r"objects: expected shape \(2, 5, 4, 4, 3\).*got \(2, 5, 3, 4, 3\)"),  # noqa: E501
        (dict(fingers=None), r"fingers: missing"),
        (dict(human="pose"), r"human: expected shape .* got str"),
    ],
)  # fmt: skip
def test_bad_outputs_fail_at_wrap_time(broken, message):
    with pytest.raises(BackboneError, match=message):
        wrap(Stub(**broken), "omm+pem", CFG)


def test_features_are_optional_without_modules():
    wrap(Stub(features=None), "none", CFG)  # only the modules read them


def test_missing_members_are_named():
    class NoStep(Stub):
        autoregressive = True

    with pytest.raises(BackboneError, match=r"NoStep lacks step\(state, human, fingers, objects\)"):
        wrap(NoStep(), "none", CFG)
    stub = Stub()
    stub.feature_dim = None
    with pytest.raises(BackboneError, match="feature_dim"):
        wrap(stub, "omm", CFG)
    with pytest.raises(BackboneError, match=r"expected an nn.Module"):
        wrap(object(), "none", CFG)
    with pytest.raises(ValueError, match="modules: expected one of"):
        wrap(Stub(), "omm+gem", CFG)
    with pytest.raises(ValueError, match="name: unknown backbone 'ltd'"):
        build_backbone("ltd", "none", CFG)
    with pytest.raises(ValueError, match=r"teacher_forcing: expected a probability"):
        wrap(Stub(), "none", CFG, teacher_forcing=1.5)


def test_wrap_time_probe_leaves_weights_statistics_and_random_state_alone():
    torch.manual_seed(0)
    backbone = BACKBONES["mtgcn"](CFG, features=True).train()
    before = {k: v.clone() for k, v in backbone.state_dict().items()}
    state = torch.random.get_rng_state()
    check_backbone(backbone, CFG, need_features=True)
    assert backbone.training
    assert torch.equal(torch.random.get_rng_state(), state)
    assert all(torch.equal(before[k], v) for k, v in backbone.state_dict().items())


class Flicker(nn.Module):
    """A gate classifier φ_c1 whose logit is a pseudo-random function of its input [g, l]: gates open
    and close across objects and steps, so a rollout holds still and moving objects alike. With
    ``labels_only`` it reads the class one-hot alone, the same in every run of a stochastic backbone."""

    def __init__(self, labels_only: bool = False) -> None:
        super().__init__()
        self.labels_only = labels_only

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.labels_only:
            x = x[..., -CFG.num_classes :] * torch.arange(CFG.num_classes, dtype=x.dtype)
        return 10.0 * torch.sin(1e3 * x.sum(-1, keepdim=True))


def flicker_gates(model: nn.Module, labels_only: bool = False) -> None:
    for stage in (model.rec_modules, model.fc_modules):
        if stage is not None and stage.omm is not None:
            stage.omm.classifier = Flicker(labels_only)


@pytest.mark.parametrize("name", sorted(BACKBONES))
@pytest.mark.parametrize("modules", ["omm", "omm+pem"])
@settings(max_examples=3, deadline=None)
@given(seed=st.integers(0, 10_000), past=st.sampled_from(["reconstruction", "ground_truth"]))
def test_gated_objects_are_bitwise_still_over_the_whole_forecast(name, modules, seed, past):
    """Acceptance: in evaluation an object whose gate is closed keeps its previous pose exactly.

    Mod is checked per run (``samples = 1``) and as the mean of its 16 runs, where a closed gate
    means closed in every run.
    """
    torch.manual_seed(seed)
    model = build_backbone(name, modules, CFG).eval()
    b = batch(seed=seed)
    for samples in sorted({1, model.samples}):
        model.samples = samples
        flicker_gates(model, labels_only=samples > 1)
        with torch.no_grad():
            out = model(b, past=past)
        start = b.past("objects") if past == "ground_truth" else out.reconstruction.objects
        seq = torch.cat([start[:, -1:], out.forecast.objects], 1)  # (B, 1 + T2, N, K, D)
        still = (seq[:, 1:] == seq[:, :-1]).flatten(3).all(-1)  # bitwise, (B, T2, N)
        gated = (out.forecast.alpha == 0) & b.object_mask[:, None]
        assert gated.any() and (~gated & b.object_mask[:, None]).any()
        assert still[gated].all()
        rec = out.reconstruction  # eq. 4: a closed gate gives the observed previous pose exactly
        obs = b.observed_objects
        previous = torch.cat([obs[:, :1], obs[:, :-1]], 1)
        shut = (rec.alpha == 0) & b.object_mask[:, None]
        assert shut.any()
        assert (rec.objects == previous).flatten(3).all(-1)[shut].all()


@pytest.mark.parametrize("name", sorted(BACKBONES))
def test_without_the_omm_objects_drift(name):
    """The property above is not vacuous: the native heads move every object a little."""
    torch.manual_seed(0)
    b = batch()
    with torch.no_grad():
        out = build_backbone(name, "none", CFG).eval()(b, past="ground_truth")
    seq = torch.cat([b.past("objects")[:, -1:], out.forecast.objects], 1)
    moved = (seq[:, 1:] != seq[:, :-1]).flatten(3).any(-1)  # (B, T2, N)
    assert moved[b.object_mask[:, None].expand_as(moved)].float().mean() > 0.9
    assert out.forecast.alpha is None and out.forecast.beta is None


@pytest.mark.parametrize("name", sorted(BACKBONES))
def test_open_gates_reproduce_the_native_backbone(name):
    """With every gate open (ground-truth motion), the OMM's scan or rollout is the native forecast."""
    torch.manual_seed(0)
    backbone = BACKBONES[name](CFG, features=True)
    plain, gated = wrap(backbone, "none", CFG), wrap(backbone, "omm", CFG)
    b = batch(seed=4)
    b.motion = b.object_mask[:, None].expand_as(b.motion).clone()
    with torch.no_grad(), torch.random.fork_rng():
        torch.manual_seed(1)
        want = plain.eval()(b, past="ground_truth").forecast
        torch.manual_seed(1)
        got = gated.eval()(b, past="ground_truth", ground_truth_labels=True).forecast
    torch.testing.assert_close(got.objects, want.objects, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(got.human, want.human)


@pytest.mark.parametrize("name", sorted(BACKBONES))
@pytest.mark.parametrize("modules", ["none", "omm", "pem", "omm+pem"])
def test_forecast_loss_terms_and_every_parameter_gets_a_gradient(name, modules):
    torch.manual_seed(0)
    model = build_backbone(name, modules, CFG).train()
    b = batch()
    terms = ForecastLoss(torch.tensor(CFG.arm_index))(model(b), b)
    expected = {"human", "object"} | ({"motion"} if "omm" in modules else set())
    expected |= {"contact", "refined"} if "pem" in modules else set()
    assert {k.split("/")[1] for k in terms if "/" in k} == expected
    terms["total"].backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None]
    assert not missing  # DDP needs no find_unused_parameters
    assert all(torch.isfinite(p.grad).all() for p in model.parameters())


@pytest.mark.parametrize("name", sorted(BACKBONES))
def test_ground_truth_labels_and_the_kept_observation(name):
    torch.manual_seed(0)
    model = build_backbone(name, "omm+pem", CFG).eval()
    b = batch(seed=5)
    with torch.no_grad():
        out = model(b, ground_truth_labels=True)
    fc, rec = out.forecast, out.reconstruction
    real = b.object_mask[:, None]
    assert torch.equal(fc.alpha.bool() & real, b.future("motion"))
    assert torch.equal(fc.contact_prediction(), b.future("contact"))
    kept = Skeleton.kit_mmm().arm_mask(0)[None, :].repeat(4, 1)
    kept[b.side == 1] = Skeleton.kit_mmm().arm_mask(1)
    assert torch.equal(rec.human[kept[:, None].expand(-1, 4, -1)], b.observed_human[kept[:, None].expand(-1, 4, -1)])


def test_mean_of_samples_is_exact_where_runs_agree():
    runs = torch.tensor([[1.1, 2.0], [1.1, 2.5], [1.1, 3.0]]).view(3, 1, 2, 1, 1).expand(3, 1, 2, 1, 3)
    stage = StageOutput(human=torch.zeros(3, 1, 1, 3), objects=runs.reshape(3, 1, 2, 1, 3),
                        human_base=torch.zeros(3, 1, 1, 3), object_proposal=torch.zeros(3, 1, 2, 1, 3),
                        sides=torch.zeros(3, 2, dtype=torch.long))  # fmt: skip
    mean = mean_of_runs(stage, 3)
    assert mean.objects.shape == (1, 1, 2, 1, 3) and mean.sides.shape == (1, 2)
    assert (mean.objects[0, 0, 0] == 1.1).all()  # bit for bit
    torch.testing.assert_close(mean.objects[0, 0, 1], torch.full((1, 3), 2.5))


def test_mod_evaluates_the_mean_of_its_samples():
    torch.manual_seed(0)
    b = batch(2, seed=6)
    model = build_backbone("mod", "omm+pem", CFG).eval()
    assert model.samples == 16
    with torch.no_grad():
        model.samples = 1
        torch.manual_seed(3)
        draws = torch.stack([model(b).forecast.human for _ in range(8)])
        model.samples = 8
        torch.manual_seed(4)
        mean = model(b).forecast.human
    assert mean.shape == draws[0].shape
    assert not torch.equal(draws[0], draws[1])  # stochastic
    spread = (draws - draws.mean(0)).abs().mean()  # a single draw's distance to the mean
    assert (mean - draws.mean(0)).abs().mean() < 0.75 * spread


def test_attach_loss_adds_the_gradient_and_keeps_the_value():
    x = torch.randn(3, requires_grad=True)
    w = torch.tensor(2.0, requires_grad=True)
    y = attach_loss(x * 1.0, 5.0 * w**2)
    assert torch.equal(y, x)
    y.sum().backward()
    torch.testing.assert_close(w.grad, torch.tensor(20.0))
    torch.testing.assert_close(x.grad, torch.ones(3))


@pytest.mark.filterwarnings("ignore:loader_or_batches")
def test_the_evaluator_runs_every_backbone():
    b = batch(4, seed=7)
    models = {name: build_backbone(name, "omm+pem", replace(CFG)) for name in sorted(BACKBONES)}
    for model in models.values():
        model.samples = 2
    results = evaluate(models, [b], rows=tuple(sorted(BACKBONES)), skeleton=Skeleton.kit_mmm())
    for name in BACKBONES:
        for column in ("-1:0", "0:2", "0:2*"):
            assert results.rows[name][column]["human"] > 0


def test_public_names():
    for name in ("Backbone", "BackboneOutput", "BackboneError", "wrap", "build_backbone", "AdaptedForecaster",
                 "MTGCN", "CAHMP", "Mod", "check_backbone", "attach_loss", "MODULE_CHOICES"):
        assert name in adapters.__all__ and hasattr(adapters, name)
