"""The Object Motion Module: exact zero drift under the hard gate, eqs. 2–4 and 10–12."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.utils.flop_counter import FlopCounterMode

from omm_pem import ObjectMotionModule, omm_gate

F_DIM, L_DIM = 6, 3


@st.composite
def omm_inputs(draw, markers=None):
    B = draw(st.integers(1, 3))
    N = draw(st.integers(1, 5))
    K = markers or draw(st.integers(1, 4))
    seed = draw(st.integers(0, 2**16))
    g = torch.Generator().manual_seed(seed)
    mask = torch.rand(B, N, generator=g) < 0.7
    return dict(
        features=torch.randn(B, N, F_DIM, generator=g),
        labels=torch.randn(B, N, L_DIM, generator=g),
        previous=torch.randn(B, N, K, 3, generator=g) * 100,
        object_mask=mask,
    ), K, seed


def make_omm(K, displacement=False, seed=0):
    torch.manual_seed(seed)
    return ObjectMotionModule(F_DIM, L_DIM, markers=K, dims=3, hidden=16, displacement=displacement)


@given(omm_inputs(), st.sampled_from([float("nan"), float("inf"), -float("inf"), 1e30]), st.booleans())
def test_hard_gate_keeps_previous_pose_bit_for_bit(inputs, poison, displacement):
    args, K, seed = inputs
    omm = make_omm(K, displacement, seed).eval()
    proposal = torch.full_like(args["previous"], poison)
    out = omm(**args, proposal=proposal)
    still = (out.alpha == 0) & args["object_mask"]
    assert torch.equal(out.pose[still], args["previous"][still])
    moving = (out.alpha == 1) & args["object_mask"]
    expected = args["previous"] + proposal if displacement else proposal
    assert torch.equal(out.pose[moving], expected[moving]) or torch.isnan(expected[moving]).all()
    assert set(out.alpha[args["object_mask"]].unique().tolist()) <= {0.0, 1.0}


@given(omm_inputs())
def test_hard_gate_on_builtin_proposal_and_padding(inputs):
    args, K, seed = inputs
    omm = make_omm(K, seed=seed).eval()
    out = omm(**args)
    pad = ~args["object_mask"]
    assert torch.equal(out.pose[pad], torch.zeros_like(out.pose[pad]))
    assert torch.equal(out.alpha[pad], torch.zeros_like(out.alpha[pad]))
    still = (out.alpha == 0) & args["object_mask"]
    assert torch.equal(out.pose[still], args["previous"][still])


@given(omm_inputs())
def test_alpha_one_gives_the_proposal(inputs):
    args, K, seed = inputs
    for displacement in (False, True):
        omm = make_omm(K, displacement, seed).eval()
        ones = torch.ones_like(args["object_mask"], dtype=torch.float32)
        out = omm(**args, alpha_override=ones)
        raw = omm.pose_head(torch.cat([args["features"], args["labels"]], -1)).view_as(args["previous"])
        expected = args["previous"] + raw if displacement else raw
        real = args["object_mask"]
        torch.testing.assert_close(out.pose[real], expected[real], rtol=0, atol=0)


@given(omm_inputs())
def test_soft_gate_is_equation_4_and_12(inputs):
    args, K, seed = inputs
    for displacement in (False, True):
        omm = make_omm(K, displacement, seed).train()
        out = omm(**args)
        x = torch.cat([args["features"], args["labels"]], -1)
        alpha = torch.sigmoid(omm.classifier(x).squeeze(-1))
        raw = omm.pose_head(x).view_as(args["previous"])
        proposal = args["previous"] + raw if displacement else raw  # eq. 11 / eq. 3
        expected = alpha[..., None, None] * proposal + (1 - alpha[..., None, None]) * args["previous"]
        real = args["object_mask"]
        torch.testing.assert_close(out.pose[real], expected[real])
        torch.testing.assert_close(out.alpha[real], alpha[real])


def test_gate_function_equals_module_path():
    prev, prop = torch.randn(2, 3, 4, 3), torch.randn(2, 3, 4, 3)
    alpha = torch.tensor([[0.2, 0.5, 0.51], [0.9, 0.0, 1.0]])
    hard = omm_gate(prop, prev, alpha, hard=True)
    assert torch.equal(hard[0, 0], prev[0, 0]) and torch.equal(hard[0, 1], prev[0, 1])
    assert torch.equal(hard[0, 2], prop[0, 2]) and torch.equal(hard[1, 1], prev[1, 1])
    soft = omm_gate(prop, prev, alpha, hard=False)
    torch.testing.assert_close(soft, alpha[..., None, None] * prop + (1 - alpha[..., None, None]) * prev)


def test_gradcheck_reaches_both_heads():
    torch.manual_seed(0)
    omm = ObjectMotionModule(4, 2, markers=2, dims=3, hidden=5).double().train()
    feats = torch.randn(2, 3, 4, dtype=torch.float64, requires_grad=True)
    labels = torch.randn(2, 3, 2, dtype=torch.float64)
    prev = torch.randn(2, 3, 2, 3, dtype=torch.float64, requires_grad=True)
    mask = torch.tensor([[True, True, False], [True, True, True]])
    assert torch.autograd.gradcheck(lambda f, p: omm(f, labels, p, mask).pose, (feats, prev))
    omm(feats, labels, prev, mask).pose.sum().backward()
    for head in (omm.classifier, omm.pose_head):
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in head.parameters())


def test_twenty_step_eval_rollout_leaves_stationary_objects_bitwise_still():
    torch.manual_seed(3)
    B, N, K = 4, 6, 4
    omm = ObjectMotionModule(F_DIM, L_DIM, markers=K, dims=3, hidden=16, displacement=True).eval()
    with torch.no_grad():
        omm.classifier[-1].bias.fill_(-1.0)  # most objects still, a few move
    start = torch.randn(B, N, K, 3) * 50
    mask = torch.ones(B, N, dtype=torch.bool)
    mask[0, -2:] = False
    pose, ever_moved = start.clone(), torch.zeros(B, N, dtype=torch.bool)
    for _ in range(20):
        out = omm(torch.randn(B, N, F_DIM) * 20, torch.randn(B, N, L_DIM), pose, mask)
        ever_moved |= out.alpha == 1
        pose = out.pose
    still = mask & ~ever_moved
    assert still.any() and (ever_moved & mask).any()
    assert torch.equal(pose[still], start[still])


def test_padded_slots_never_change_real_outputs():
    torch.manual_seed(1)
    omm = ObjectMotionModule(F_DIM, L_DIM, markers=4, dims=3, hidden=16).eval()
    feats, labels, prev = torch.randn(2, 3, F_DIM), torch.randn(2, 3, L_DIM), torch.randn(2, 3, 4, 3)
    mask = torch.ones(2, 3, dtype=torch.bool)
    small = omm(feats, labels, prev, mask)
    pad = lambda t, v: torch.cat([t, torch.full((2, 2, *t.shape[2:]), v)], 1)  # noqa: E731
    big = omm(pad(feats, 1e6), pad(labels, -7.0), pad(prev, float("nan")), pad(mask, False))
    assert torch.equal(big.pose[:, :3], small.pose) and torch.equal(big.alpha[:, :3], small.alpha)
    assert torch.equal(big.pose[:, 3:], torch.zeros_like(big.pose[:, 3:]))


@settings(max_examples=25, deadline=None)
@given(omm_inputs(), st.booleans())
def test_packing_the_real_objects_gives_the_unpacked_outputs_and_gradients(inputs, displacement):
    """In training φ_c1 and φ_p run on the real objects only (``pack_objects``); nothing else moves."""
    args, K, seed = inputs
    packed, plain = make_omm(K, displacement, seed).train(), make_omm(K, displacement, seed).train()
    plain.pack_objects = False
    weight = torch.randn(args["previous"].shape, generator=torch.Generator().manual_seed(seed))
    results = []
    for omm in (packed, plain):
        features = args["features"].clone().requires_grad_(True)
        out = omm(**{**args, "features": features})
        loss = (out.pose * weight).sum() + out.alpha_logit.square().sum()
        grads = torch.autograd.grad(loss, [features, *omm.parameters()], allow_unused=True)
        results.append((out, grads))
    (a, grads_a), (b, grads_b) = results
    for name in ("pose", "proposal", "alpha", "alpha_logit"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), rtol=1e-5, atol=1e-4)
    for ga, gb in zip(grads_a, grads_b, strict=True):
        torch.testing.assert_close(ga, gb, rtol=1e-5, atol=1e-4)


def test_the_packed_heads_keep_the_features_not_gathered_rows():
    """Packed, φ_c1's and φ_p's first layers keep the features and labels they were given (here a
    slice of a larger tensor, as the heads pass the object rows of the GRU features) for the
    backward pass: neither the (B, N, F + L) concatenation nor the (M, F + L) gathered rows, which
    the unpacked path does keep. Outputs and gradients are the unpacked ones."""
    torch.manual_seed(0)
    B, N, K = 3, 4, 4
    mask = torch.tensor([[True, True, False, False], [True, False, False, False], [True] * 4])
    M = int(mask.sum())
    g_all = torch.randn(B, N + 1, F_DIM, requires_grad=True)  # objects, then the human
    labels, previous = torch.randn(B, N, L_DIM), torch.randn(B, N, K, 3)
    weights = ObjectMotionModule(F_DIM, L_DIM, markers=K, dims=3, hidden=16).state_dict()
    results = []
    for pack in (True, False):
        omm = ObjectMotionModule(F_DIM, L_DIM, markers=K, dims=3, hidden=16, pack_objects=pack).train()
        omm.load_state_dict(weights)
        shapes: list[tuple[int, ...]] = []

        def pack(t, shapes=shapes):
            shapes.append(tuple(t.shape))
            return t

        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            out = omm(g_all[:, :N], labels, previous, mask)
        loss = out.pose.square().sum() + out.alpha_logit.sum()
        results.append((out, torch.autograd.grad(loss, [g_all, *omm.parameters()]), shapes))
    (a, grads_a, kept), (b, grads_b, plain_kept) = results
    joined = {(B, N, F_DIM + L_DIM), (B * N, F_DIM + L_DIM), (M, F_DIM + L_DIM)}
    assert not joined & set(kept), kept
    assert joined & set(plain_kept)  # the check can fail
    for name in ("pose", "proposal", "alpha", "alpha_logit"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), rtol=1e-5, atol=1e-5)
    for ga, gb in zip(grads_a, grads_b, strict=True):
        torch.testing.assert_close(ga, gb, rtol=1e-5, atol=1e-5)


def _matmul_flops(fn) -> int:
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


@pytest.mark.parametrize("pack", [True, False])
def test_padded_slots_cost_no_products_in_training(pack):
    """Packed, a batch with M real objects of B·N slots costs the products of M objects."""
    torch.manual_seed(0)
    omm = ObjectMotionModule(F_DIM, L_DIM, markers=4, dims=3, hidden=16, pack_objects=pack).train()
    mask = torch.tensor([[True, False, False, True], [False, True, False, False]])  # M = 3 of 8
    B, N = mask.shape
    padded = _matmul_flops(lambda: omm(torch.randn(B, N, F_DIM), torch.randn(B, N, L_DIM),
                                       torch.randn(B, N, 4, 3), mask))
    real = _matmul_flops(lambda: omm(torch.randn(1, 3, F_DIM), torch.randn(1, 3, L_DIM),
                                     torch.randn(1, 3, 4, 3), torch.ones(1, 3, dtype=torch.bool)))
    assert real > 0
    assert padded == (real if pack else real * 8 // 3)


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(features=torch.randn(2, 3)), "features: expected shape"),
        (dict(features=torch.randn(2, 3, F_DIM + 1)), "last size"),
        (dict(labels=torch.randn(2, 4, L_DIM)), "labels: expected B, N"),
        (dict(previous=torch.randn(2, 3, 5, 3)), "previous: expected"),
        (dict(object_mask=torch.ones(2, 3)), "object_mask: expected a bool tensor"),
        (dict(object_mask=torch.ones(2, 4, dtype=torch.bool)), "features: expected B, N"),
        (dict(proposal=torch.randn(2, 3, 4)), "proposal: expected shape"),
    ],
)
def test_bad_input_names_the_argument(change, match):
    omm = ObjectMotionModule(F_DIM, L_DIM, markers=4, dims=3, hidden=8)
    args = dict(features=torch.randn(2, 3, F_DIM), labels=torch.randn(2, 3, L_DIM),
                previous=torch.randn(2, 3, 4, 3), object_mask=torch.ones(2, 3, dtype=torch.bool))
    args.update(change)
    with pytest.raises(ValueError, match=match):
        omm(**args)
