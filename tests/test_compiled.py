"""CompiledForecaster: the compiled forward pass equals the eager one, and stationary objects stay
bit for bit still through it. A module-scoped compile of a tiny model (``mode="default"``, the
fast-compiling mode), unrolled and per step, serves every test that runs it."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from omm_pem import BimanualForecaster, CompiledForecaster, ForecasterConfig
from omm_pem.data.random_batch import random_batch

TINY = dict(num_objects=4, bps_size=8, observed=3, future=4, node_dim=16, hidden=16, head_hidden=16,
            refiner_hidden=16, refiner_width=16)


def _batch(cfg: ForecasterConfig, B: int = 2, seed: int = 0):
    return random_batch(B, num_objects=cfg.num_objects, bps_size=cfg.bps_size, observed=cfg.observed,
                        future=cfg.future, fingers=cfg.fingers, min_objects=2, seed=seed)


@pytest.fixture(scope="module", params=[True, False], ids=["unrolled", "per-step"])
def models(request):
    """The tiny model and its compiled copy: the whole forward pass in one graph (the default) or
    one graph per rollout step."""
    torch.manual_seed(0)
    cfg = ForecasterConfig(**TINY)
    model = BimanualForecaster(cfg).eval()
    return model, CompiledForecaster(model, mode="default", unroll=request.param)


def _close(a: torch.Tensor | None, b: torch.Tensor | None) -> bool:
    return (a is None and b is None) or torch.allclose(a, b, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("past", ["reconstruction", "ground_truth"])
def test_compiled_forward_equals_eager(models, past):
    model, fast = models
    batch = _batch(model.config)
    with torch.no_grad():
        want = model(batch, past=past)
    got = fast(batch, past=past)
    for stage in ("reconstruction", "forecast"):
        w, g = getattr(want, stage), getattr(got, stage)
        for field in ("human", "objects", "fingers", "alpha", "beta", "contact_logits"):
            assert _close(getattr(w, field), getattr(g, field)), f"{stage}.{field}"
        assert torch.equal(w.alpha, g.alpha) and torch.equal(w.beta, g.beta)  # the same decisions


def test_new_data_of_the_same_shape_reuses_the_graphs_and_stays_equal(models):
    """Batches of the same shape with other numbers of real objects run the graphs already made:
    nothing is compiled again (TorchDynamo's count of compiled frames stays), and the forecasts
    stay equal to the eager model's."""
    model, fast = models
    fast(_batch(model.config))  # compiled (once, for the module) before counting
    compiled = torch._dynamo.utils.counters["stats"]["unique_graphs"]
    real = set()
    for seed in (1, 2, 4):
        batch = _batch(model.config, seed=seed)
        real.add(tuple(batch.object_mask.sum(1).tolist()))
        with torch.no_grad():
            want = model(batch).forecast
        got = fast(batch).forecast
        assert _close(want.objects, got.objects) and _close(want.human, got.human)
    assert len(real) > 1, "the test needs batches with different numbers of real objects"
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == compiled


def test_gated_objects_are_bitwise_still_through_the_compiled_rollout(models):
    """Where the hard α is 0 the object keeps its previous pose exactly, at every forecast step."""
    model, fast = models
    batch = _batch(model.config, seed=3)
    out = fast(batch)
    objects = torch.cat([out.reconstruction.objects[:, -1:], out.forecast.objects], dim=1)  # (B, 1 + T2, N, K, D)
    alpha, real = out.forecast.alpha, batch.object_mask[:, None].expand_as(out.forecast.alpha)
    shut = (alpha == 0) & real
    assert shut.any() and (alpha[real] == 1).any(), "the test needs both gate decisions"
    assert torch.equal(objects[:, 1:][shut], objects[:, :-1][shut])


def test_the_bimanual_configuration_with_plain_heads_compiles_without_a_reconstruction_stage():
    torch.manual_seed(2)
    cfg = ForecasterConfig(**TINY, use_modules=False, bimanual_input=True)
    model = BimanualForecaster(cfg).eval()
    batch = _batch(cfg, seed=6)
    with torch.no_grad():
        want = model(batch)
    got = CompiledForecaster(model, mode="default", cpp_wrapper=False)(batch)  # the Python wrapper too
    assert got.reconstruction is None and want.reconstruction is None
    assert _close(want.forecast.human, got.forecast.human) and _close(want.forecast.objects, got.forecast.objects)


def test_the_wrapper_keeps_the_weights_it_was_made_with(models):
    """Training the original model further does not reach the compiled copy."""
    model, fast = models
    batch = _batch(model.config, seed=5)
    before = fast(batch).forecast.human
    saved = {k: v.clone() for k, v in model.state_dict().items()}
    try:
        with torch.no_grad():
            for p in model.parameters():
                p.add_(1.0)
            assert not torch.allclose(model(batch).forecast.human, before)  # the original did change
        assert torch.equal(fast(batch).forecast.human, before)
    finally:
        model.load_state_dict(saved)


def test_each_wrapper_counts_its_own_graphs():
    """With TorchDynamo's limit of graphs per code object at 1, a second wrapper (another model,
    the same shapes) still compiles and forecasts with its own weights: the wrappers' copies share
    the code of ``forward``, but each keeps its own graphs. Without that, the second one would run
    eager, and a process comparing nine checkpoints would do so at the default limit."""
    cfg = ForecasterConfig(**{**TINY, "observed": 2, "future": 2})
    batch = _batch(cfg)
    graphs = torch._dynamo.utils.counters["stats"]
    with torch._dynamo.config.patch(recompile_limit=1):
        for seed in (7, 8):
            torch.manual_seed(seed)
            model = BimanualForecaster(cfg).eval()
            before = graphs["unique_graphs"]
            got = CompiledForecaster(model, mode="default", cpp_wrapper=False)(batch).forecast
            assert graphs["unique_graphs"] == before + 1, f"the wrapper of seed {seed} did not compile"
            with torch.no_grad():
                want = model(batch).forecast
            assert _close(want.objects, got.objects) and _close(want.human, got.human)


def test_bad_arguments_are_named():
    cfg = ForecasterConfig(**TINY)
    model = BimanualForecaster(cfg)
    with pytest.raises(TypeError, match="model: expected a BimanualForecaster, got Linear"):
        CompiledForecaster(torch.nn.Linear(2, 2))
    with pytest.raises(ValueError, match="mode: expected one of .*'reduce-overhead'"):
        CompiledForecaster(model, mode="reduce-overhead")
    fast = CompiledForecaster(model, mode="default")
    batch = _batch(cfg)
    with pytest.raises(TypeError, match="batch: expected a Batch, got dict"):
        fast({"human": batch.human})
    with pytest.raises(ValueError, match="past: expected one of"):
        fast(batch, past="future")
    with pytest.raises(ValueError, match="observed is 4 but the model was built for 3"):
        fast(random_batch(2, num_objects=4, bps_size=8, observed=4, future=4))
    meta = dataclasses.replace(batch, human=batch.human.to("meta"))
    with pytest.raises(ValueError, match="batch: on meta, but the compiled model is on cpu"):
        fast(meta)


def test_the_contact_classifier_compiles_right_with_the_default_mode_and_frozen_weights():
    """The wrapper's default mode with frozen weights, on the one piece it once got wrong: TorchInductor's
    CPU matrix-product template (torch 2.13) read a column slice of a frozen weight from the weight's
    first columns, so the side columns of φ_c2's first layer, taken by a product with the side one-hot,
    gave every side the weights of the first two feature columns instead. The whole model takes minutes
    to compile in this mode; the classifier alone takes seconds."""
    import inspect

    from omm_pem.pem import ContactClassifier

    mode = inspect.signature(CompiledForecaster).parameters["mode"].default
    torch.manual_seed(0)
    classifier = ContactClassifier(16, 5, hidden=16).eval().requires_grad_(False)
    features, labels = torch.randn(2, 5, 16), torch.randn(2, 5, 5)
    sides, mask = torch.tensor([[0, 1], [1, 0]]), torch.tensor([[True, True, False, True]] * 2)
    with torch.no_grad(), torch._inductor.config.patch(freezing=True):
        compiled = torch.compile(classifier, mode=mode, dynamic=False)
        got = compiled(features, labels, sides, mask)
        want = classifier(features, labels, sides, mask)
    assert torch.equal(torch.isinf(got), torch.isinf(want))
    assert torch.allclose(got.nan_to_num(0.0, neginf=0.0), want.nan_to_num(0.0, neginf=0.0), rtol=1e-4, atol=1e-5)


def test_the_refiner_compiles_right_with_the_default_mode_and_frozen_weights():
    """The same defect with a row slice: TorchInductor's template (torch 2.13, max-autotune, frozen
    weights) read ``w[P:]``, the condition rows of Φ's folded first weight, from ``w``'s first rows.
    A rollout step takes Φ's BPS products once and multiplies the condition columns alone, so the
    folded weights keep those rows as a tensor of their own. Φ alone, both ways (from the BPS and
    from its products), compiled in the wrapper's default mode, equals the eager Φ."""
    import inspect

    from omm_pem import GrabNetRefiner, Skeleton

    mode = inspect.signature(CompiledForecaster).parameters["mode"].default
    torch.manual_seed(0)
    phi = GrabNetRefiner(53, 3, 4, Skeleton.kit_mmm().arm_index, bps_size=16, fingers=19, hidden=16, width=16)
    phi = phi.eval().requires_grad_(False)
    context, markers = torch.randn(2, 53, 3) * 30, torch.randn(2, 4, 3) * 10 + 40
    table, side, index = torch.rand(3, 16), torch.tensor([0, 1]), torch.tensor([2, 0])

    def refine(context, markers, table, side, index, products):
        return phi(context, markers, table, side, bps_index=index, bps_products=products)

    with torch.no_grad(), torch._inductor.config.patch(freezing=True):
        products = phi.bps_products(table)
        compiled = torch.compile(refine, mode=mode, dynamic=False)
        for given in (products, None):
            got = compiled(context, markers, table, side, index, given)
            want = refine(context, markers, table, side, index, given)
            torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)


def test_a_weight_used_at_every_unrolled_step_is_packed_once():
    """TorchInductor's CPU matrix-product template (max-autotune, frozen weights) packs the weight of
    each product into a constant of its own, so an unrolled loop over one Linear held a packed copy per
    step. Within ``shared_equal_constants`` (which the wrapper compiles in) the later steps take the
    first one's constant, and the result is the eager one."""
    import inspect

    from omm_pem.model.compiled import shared_equal_constants

    mode = inspect.signature(CompiledForecaster).parameters["mode"].default
    torch.manual_seed(0)
    layer = torch.nn.Linear(32, 32).eval().requires_grad_(False)

    def rollout(x):
        for _ in range(4):
            x = torch.tanh(layer(x))
        return x

    x = torch.randn(3, 32)
    with torch.no_grad(), torch._inductor.config.patch(freezing=True), shared_equal_constants() as shared:
        got = torch.compile(rollout, mode=mode, dynamic=False)(x)
    assert len(shared) >= 3  # steps 2-4 reuse step 1's packed weight (and bias)
    torch.testing.assert_close(got, rollout(x), rtol=1e-5, atol=1e-6)
    with shared_equal_constants() as outside:  # nothing compiles here: nothing is shared
        rollout(x)
    assert outside == []


def test_the_wrapper_compiles_with_shared_constants_unless_told_not_to():
    from torch._inductor.graph import GraphLowering

    plain = GraphLowering.allocate_non_dup_const_name
    model = BimanualForecaster(ForecasterConfig(**TINY))
    with CompiledForecaster(model, mode="default")._settings():
        assert GraphLowering.allocate_non_dup_const_name is not plain
    assert GraphLowering.allocate_non_dup_const_name is plain  # put back after the block
    with CompiledForecaster(model, mode="default", share_constants=False)._settings():
        assert GraphLowering.allocate_non_dup_const_name is plain
