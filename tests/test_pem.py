"""The Pose Ensemble Module: contact selection, refinement and the arm replacement of eqs. 8, 16, 17."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from omm_pem import PoseEnsembleModule, Skeleton
from omm_pem.pem import ContactClassifier

SKEL = Skeleton.kit_mmm()
J, D, K, FEAT, LAB, FINGERS, P = SKEL.num_joints, 3, 4, 12, 5, 19, 16


def make_pem(seed=0, **kw):
    torch.manual_seed(seed)
    return PoseEnsembleModule(FEAT, LAB, J, D, K, SKEL.arm_index, fingers=FINGERS, bps_size=P,
                              refiner_hidden=16, refiner_width=16, classifier_hidden=16,
                              decoder_hidden=16, **kw)


@st.composite
def pem_inputs(draw):
    B = draw(st.integers(1, 3))
    N = draw(st.integers(1, 4))
    S = draw(st.sampled_from([1, 2]))
    g = torch.Generator().manual_seed(draw(st.integers(0, 2**16)))
    mask = torch.rand(B, N, generator=g) < 0.7
    mask[:, 0] = True
    sides = torch.tensor([[0, 1]]).expand(B, 2) if S == 2 else torch.randint(2, (B, 1), generator=g)
    return dict(
        features=torch.randn(B, N + 1, FEAT, generator=g),
        labels=torch.randn(B, N + 1, LAB, generator=g),
        objects=torch.randn(B, N, K, D, generator=g) * 20,
        object_mask=mask,
        sides=sides.contiguous(),
        bps=torch.rand(B, N, P, generator=g),
    )


@given(pem_inputs(), st.booleans())
def test_beta_is_one_hot_and_padded_objects_never_selected(args, training):
    pem = make_pem().train(training)
    out = pem(**args)
    B, S, E = out.beta.shape
    hard = torch.nn.functional.one_hot(out.beta.argmax(-1), E).float()
    torch.testing.assert_close(out.beta.detach(), hard, rtol=0, atol=1e-6)
    pad = torch.cat([~args["object_mask"], torch.zeros(B, 1, dtype=torch.bool)], 1)
    assert not (hard.bool() & pad[:, None]).any()
    assert torch.isinf(out.contact_logits[pad[:, None].expand(B, S, E)]).all()


@given(pem_inputs())
def test_eval_is_deterministic_and_joints_outside_arms_equal_base(args):
    pem = make_pem().eval()
    a, b = pem(**args), pem(**args)
    assert torch.equal(a.pose, b.pose) and torch.equal(a.beta, b.beta)
    refined = torch.zeros(J, dtype=torch.bool)
    for s in args["sides"].unique():
        refined[SKEL.arm_index[s]] = True
    for training in (False, True):
        out = pem.train(training)(**args)
        keep = torch.ones(args["sides"].shape[0], J, dtype=torch.bool)
        for i, row in enumerate(args["sides"]):
            for s in row:
                keep[i, SKEL.arm_index[s]] = False
        assert torch.equal(out.pose[keep], out.base_pose[keep])


@given(pem_inputs())
def test_no_contact_gives_psi_and_contact_gives_phi(args):
    pem = make_pem().eval()
    B, N = args["object_mask"].shape
    S = args["sides"].shape[1]
    none = pem(**args, contact_override=torch.full((B, S), N))
    assert torch.equal(none.pose, none.base_pose) and torch.equal(none.fingers, none.base_fingers)
    obj = torch.zeros(B, S, dtype=torch.long)  # slot 0 is always real
    out = pem(**args, contact_override=obj)
    side = args["sides"][:, -1]
    phi = pem.refiner(out.base_pose, args["objects"][:, 0], args["bps"][:, 0], side)
    A = SKEL.num_arm_joints
    arm = torch.stack([out.pose[i, SKEL.arm_index[s]] for i, s in enumerate(side)])
    torch.testing.assert_close(arm.flatten(1), phi[:, : A * D], rtol=1e-6, atol=1e-5)
    fingers = out.fingers[torch.arange(B), side]
    torch.testing.assert_close(fingers, phi[:, A * D :], rtol=1e-6, atol=1e-5)


def test_sides_are_applied_in_order():
    pem = make_pem().eval()
    torch.manual_seed(5)
    B, N = 2, 3
    kw = dict(features=torch.randn(B, N + 1, FEAT), labels=torch.randn(B, N + 1, LAB),
              objects=torch.randn(B, N, K, D) * 20, object_mask=torch.ones(B, N, dtype=torch.bool),
              bps=torch.rand(B, N, P))
    left_twice = torch.zeros(B, 2, dtype=torch.long)
    later_wins = pem(**kw, sides=left_twice, contact_override=torch.tensor([[0, 1]] * B))
    only_second = pem(**kw, sides=left_twice[:, :1], contact_override=torch.tensor([[1]] * B))
    # Φ runs on 2·B rows in one call and on B rows in the other; a BLAS may round a row's product
    # differently with the number of rows, so the arms agree to rounding, the rest exactly.
    arm = torch.zeros(53, dtype=torch.bool)
    arm[SKEL.arm_index[0]] = True
    torch.testing.assert_close(later_wins.pose, only_second.pose, rtol=1e-6, atol=1e-5)
    assert torch.equal(later_wins.pose[:, ~arm], only_second.pose[:, ~arm])
    first_kept = pem(**kw, sides=left_twice, contact_override=torch.tensor([[0, N]] * B))
    only_first = pem(**kw, sides=left_twice[:, :1], contact_override=torch.tensor([[0]] * B))
    torch.testing.assert_close(first_kept.pose, only_first.pose, rtol=1e-6, atol=1e-5)
    assert torch.equal(first_kept.pose[:, ~arm], only_first.pose[:, ~arm])
    # the two selections give different arms, so the comparisons above are not vacuous
    assert not torch.allclose(first_kept.pose[:, arm], later_wins.pose[:, arm])
    both = pem(**kw, sides=torch.tensor([[0, 1]] * B), contact_override=torch.tensor([[0, 1]] * B))
    for s, obj in ((0, 0), (1, 1)):
        phi = pem.refiner(both.base_pose, kw["objects"][:, obj], kw["bps"][:, obj], torch.full((B,), s))
        torch.testing.assert_close(both.pose[:, SKEL.arm_index[s]].flatten(1), phi[:, :27], rtol=1e-6, atol=1e-5)


@given(pem_inputs())
def test_selected_only_equals_refining_every_object(args):
    pem = make_pem().eval()
    fast = pem(**args, selected_only=True)
    full = pem(**args, selected_only=False)
    assert fast.refined is None and full.refined is not None
    torch.testing.assert_close(fast.pose, full.pose, rtol=1e-6, atol=1e-5)
    assert torch.equal(fast.beta, full.beta)


def test_padded_objects_never_change_real_outputs():
    pem = make_pem().eval()
    torch.manual_seed(2)
    B, N = 2, 2
    kw = dict(features=torch.randn(B, N + 1, FEAT), labels=torch.randn(B, N + 1, LAB),
              objects=torch.randn(B, N, K, D), object_mask=torch.ones(B, N, dtype=torch.bool),
              bps=torch.rand(B, N, P), sides=torch.tensor([[0, 1]] * B))
    small = pem(**kw, selected_only=False)

    def pad(t, fill):
        extra = torch.full((B, 2, *t.shape[2:]), fill, dtype=t.dtype)
        return torch.cat([t[:, :N], extra, t[:, N:]], 1)

    big = pem(features=pad(kw["features"], 1e3), labels=pad(kw["labels"], 9.0),
              objects=pad(kw["objects"], 1e4), object_mask=pad(kw["object_mask"], False),
              bps=pad(kw["bps"], 5.0), sides=kw["sides"], selected_only=False)
    assert torch.equal(big.pose, small.pose)
    assert torch.equal(big.beta[..., :N], small.beta[..., :N]) and torch.equal(big.beta[..., -1], small.beta[..., -1])
    assert torch.equal(big.refined[:, :, N:], torch.zeros_like(big.refined[:, :, N:]))


def test_straight_through_gradient_reaches_the_classifier():
    pem = make_pem(tau=0.5).train()
    torch.manual_seed(0)
    B, N = 4, 3
    out = pem(torch.randn(B, N + 1, FEAT), torch.randn(B, N + 1, LAB), torch.randn(B, N, K, D),
              torch.ones(B, N, dtype=torch.bool), torch.tensor([[0, 1]] * B), bps=torch.rand(B, N, P))
    out.pose.square().sum().backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in pem.classifier.parameters())


def test_bad_input_names_the_argument():
    pem = make_pem()
    B, N = 2, 3
    ok = dict(features=torch.randn(B, N + 1, FEAT), labels=torch.randn(B, N + 1, LAB),
              objects=torch.randn(B, N, K, D), object_mask=torch.ones(B, N, dtype=torch.bool),
              sides=torch.tensor([[0]] * B), bps=torch.rand(B, N, P))
    cases = [
        (dict(features=torch.randn(B, N, FEAT)), "features: expected B, N\\+1"),
        (dict(object_mask=torch.ones(B, N)), "object_mask: expected a bool"),
        (dict(sides=torch.tensor([[0.0]] * B)), "sides: expected a long"),
        (dict(objects=torch.randn(B + 1, N, K, D)), "objects: expected B, N"),
        (dict(bps=None), "bps: expected"),
        (dict(contact_override=torch.zeros(B, 2, dtype=torch.long)), "contact_override"),
    ]
    for change, match in cases:
        with pytest.raises(ValueError, match=match):
            pem(**{**ok, **change})
    with pytest.raises(ValueError, match="tau"):
        make_pem(tau=0.0)


@settings(max_examples=20, deadline=None)
@given(st.integers(1, 3), st.integers(1, 5), st.integers(1, 2), st.integers(0, 2**16), st.booleans())
def test_contact_classifier_equals_the_concatenated_input(B, N, S, seed, pack):
    """φ_c2 adds the side as a bias of its first layer; that is the MLP on [g_j, l_j, onehot(s)],
    whether training computes the real entities only (``pack_objects``) or every slot."""
    g = torch.Generator().manual_seed(seed)
    clf = ContactClassifier(6, 4, hidden=8, pack_objects=pack)
    features, labels = torch.randn(B, N + 1, 6, generator=g), torch.randn(B, N + 1, 4, generator=g)
    sides = torch.randint(0, 2, (B, S), generator=g)
    mask = torch.rand(B, N, generator=g) < 0.7
    x = torch.cat([torch.cat([features, labels], -1).unsqueeze(1).expand(B, S, N + 1, 10),
                   torch.nn.functional.one_hot(sides, 2).float().unsqueeze(2).expand(B, S, N + 1, 2)], -1)
    plain = clf.net(x).squeeze(-1)
    real = torch.cat([mask, torch.ones(B, 1, dtype=torch.bool)], 1)[:, None].expand(B, S, N + 1)
    out = clf(features, labels, sides, mask)
    torch.testing.assert_close(out[real], plain[real], rtol=1e-5, atol=1e-6)
    assert torch.isneginf(out[~real]).all()
    with torch.no_grad():  # without gradients the first layer reads the concatenation: the same
        torch.testing.assert_close(clf(features, labels, sides, mask), out, rtol=1e-5, atol=1e-6)
    # while training, W_g g + W_l l in place of the concatenation: the same gradients
    f, lab = features.clone().requires_grad_(True), labels.clone().requires_grad_(True)
    wrt = [f, lab, *clf.parameters()]
    weight = torch.randn(B, S, N + 1, generator=g).masked_fill(~real, 0.0)
    grads = torch.autograd.grad(clf(f, lab, sides, mask).masked_fill(~real, 0.0).mul(weight).sum(), wrt)
    x = torch.cat([torch.cat([f, lab], -1).unsqueeze(1).expand(B, S, N + 1, 10), x[..., 10:]], -1)
    ref = torch.autograd.grad(clf.net(x).squeeze(-1).mul(weight).sum(), wrt)
    for a, b in zip(grads, ref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("pack", [True, False])
def test_contact_classifier_spends_no_products_on_padded_objects_in_training(pack):
    """Packed, M real entities of B·(N+1) slots cost the products of M entities (and the side
    biases, B·S rows, either way)."""
    from torch.utils.flop_counter import FlopCounterMode

    torch.manual_seed(0)
    clf = ContactClassifier(6, 4, hidden=8, pack_objects=pack).train()

    def flops(mask):
        B, E = mask.shape[0], mask.shape[1] + 1
        with FlopCounterMode(display=False) as counter:
            clf(torch.randn(B, E, 6), torch.randn(B, E, 4), torch.tensor([[0, 1]] * B), mask)
        return counter.get_total_flops()

    sparse = flops(torch.tensor([[True, False, False, False], [False, False, False, False]]))  # 3 of 10
    dense = flops(torch.ones(2, 4, dtype=torch.bool))  # 10 of 10
    side_part = 2 * (2 * 2 * 2 * 8)  # the one-hot product, (B·S, 2) @ (2, H), forward
    assert (sparse - side_part) * (10 if pack else 1) == (dense - side_part) * (3 if pack else 1)


@settings(max_examples=10, deadline=None)
@given(pem_inputs(), st.booleans(), st.booleans(), st.integers(0, 2**16))
def test_the_pose_read_once_per_row_equals_the_pose_gathered_per_pair(args, pack, training, seed):
    """Φ reading each row's pose once for all its (side, object) pairs (``pose_table``, the fast
    path) gives the output, the refined candidates, the running statistics and the gradients (the
    context pose's and the refiner's) of the plain path, which gathers the pose for every pair. In
    float64: the two sum their products in different orders, and some weight gradients are sums
    that BatchNorm's backward pass makes cancel, whose float32 rounding would differ between them."""
    pem = make_pem(seed=1, pack_objects=pack).double().train(training)
    ref = make_pem(seed=1, pack_objects=pack, pose_table=False).double().train(training)
    args = {k: v.double() if v.is_floating_point() else v for k, v in args.items()}
    B = args["object_mask"].shape[0]
    context = torch.randn(B, J, D, generator=torch.Generator().manual_seed(seed), dtype=torch.float64) * 30
    results = []
    for model in (pem, ref):
        pose = context.clone().requires_grad_(True)
        torch.manual_seed(2)
        out = model(**args, context_pose=pose, selected_only=False)
        loss = out.refined.square().sum() + out.pose.square().sum()
        results.append((out, torch.autograd.grad(loss, [pose, *model.refiner.parameters()])))
    (out, grads), (want, want_grads) = results
    torch.testing.assert_close(out.refined, want.refined)
    torch.testing.assert_close(out.pose, want.pose)
    for a, b in zip(pem.buffers(), ref.buffers(), strict=True):
        torch.testing.assert_close(a, b)
    for a, b in zip(grads, want_grads, strict=True):
        torch.testing.assert_close(a, b)
    pem.eval(), ref.eval()
    torch.testing.assert_close(pem(**args, context_pose=context).pose, ref(**args, context_pose=context).pose)


@settings(max_examples=10, deadline=None)
@given(pem_inputs(), st.booleans(), st.integers(0, 2**16))
def test_a_shared_bps_table_equals_the_bps_repeated_per_row(args, pack, seed):
    """Rows that share windows may pass one BPS per window and ``bps_index``: with Φ reading it as a
    table (the fast path), in training and in evaluation, packed or not, the output, the refined
    candidates, the refiner's running statistics and the gradients are those of the plain path
    (``bps_table=False``) given the BPS repeated row by row."""
    B = args["object_mask"].shape[0]
    g = torch.Generator().manual_seed(seed)
    windows = 1 + B // 2
    index = torch.randint(windows, (B,), generator=g)
    table = torch.rand(windows, args["bps"].shape[1], P, generator=g)
    shared = dict(args, bps=table, bps_index=index)
    repeated = dict(args, bps=table[index])
    for training in (True, False):
        pem = make_pem(seed=1, pack_objects=pack).train(training)
        ref = make_pem(seed=1, pack_objects=pack, bps_table=False).train(training)
        torch.manual_seed(2)
        out = pem(**shared, selected_only=False)
        torch.manual_seed(2)
        want = ref(**repeated, selected_only=False)
        torch.testing.assert_close(out.refined, want.refined, rtol=1e-5, atol=1e-4)
        torch.testing.assert_close(out.pose, want.pose, rtol=1e-5, atol=1e-4)
        for a, b in zip(pem.buffers(), ref.buffers(), strict=True):
            torch.testing.assert_close(a, b)
        grads = torch.autograd.grad(out.refined.square().sum(), list(pem.refiner.parameters()))
        ref_grads = torch.autograd.grad(want.refined.square().sum(), list(ref.refiner.parameters()))
        for a, b in zip(grads, ref_grads, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-3)
    pem.eval()
    torch.testing.assert_close(pem(**shared).pose, pem(**repeated).pose)  # Φ for the selected object only


def test_bps_index_is_checked():
    pem = make_pem()
    B, N = 2, 3
    kw = dict(features=torch.randn(B, N + 1, FEAT), labels=torch.randn(B, N + 1, LAB),
              objects=torch.randn(B, N, K, D), object_mask=torch.ones(B, N, dtype=torch.bool),
              sides=torch.tensor([[0, 1]] * B))
    with pytest.raises(ValueError, match=r"bps_index: expected B = 2 rows like object_mask, got \(3,\)"):
        pem(**kw, bps=torch.rand(1, N, P), bps_index=torch.zeros(3, dtype=torch.long))
    with pytest.raises(ValueError, match="bps_index: expected a long tensor"):
        pem(**kw, bps=torch.rand(1, N, P), bps_index=torch.zeros(2))
    with pytest.raises(ValueError, match=r"bps: expected \(2, 3, P\) like object_mask, got \(1, 3, 16\)"):
        pem(**kw, bps=torch.rand(1, N, P))


@settings(max_examples=10, deadline=None)
@given(pem_inputs(), st.booleans(), st.booleans(), st.booleans())
def test_bps_products_taken_once_give_the_pose_of_the_bps(args, table, selected, inference):
    """A rollout may take Φ's products with each object's BPS once (``bps_products``) and pass
    them at every step: in evaluation, with or without a BPS table, for the selected object or
    every object, under ``no_grad`` or ``inference_mode``, the pose and the refined candidates
    are those computed from the BPS itself."""
    pem = make_pem(seed=3, bps_table=table).eval()
    context = torch.inference_mode() if inference else torch.no_grad()
    with context:
        products = pem.bps_products(args["bps"])
        B, N = args["object_mask"].shape
        assert products.shape == (B, N, 2 * (16 + 16))
        out = pem(**args, selected_only=selected, bps_products=products)
        want = pem(**args, selected_only=selected)
    torch.testing.assert_close(out.pose, want.pose, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(out.fingers, want.fingers, rtol=1e-5, atol=1e-4)
    if not selected:
        torch.testing.assert_close(out.refined, want.refined, rtol=1e-5, atol=1e-4)


def test_bps_products_exist_in_evaluation_only_and_are_checked():
    """Where Φ cannot fold its BatchNorms (training, gradients) there are no products to take, and
    passing some is an error that says so; products of the wrong shape are named."""
    pem = make_pem()
    B, N = 2, 3
    bps = torch.rand(B, N, P)
    kw = dict(features=torch.randn(B, N + 1, FEAT), labels=torch.randn(B, N + 1, LAB),
              objects=torch.randn(B, N, K, D), object_mask=torch.ones(B, N, dtype=torch.bool),
              sides=torch.tensor([[0, 1]] * B), bps=bps)
    assert pem.bps_products(bps) is None  # training
    pem.eval()
    assert pem.bps_products(bps) is None  # gradients on
    assert pem.bps_products(None) is None
    with torch.no_grad():
        products = pem.bps_products(bps)
        with pytest.raises(ValueError, match=r"bps_products: expected \(2, 3\) \+ \(X,\) like bps, got \(1, 3, 64\)"):
            pem(**kw, bps_products=products[:1])
        with pytest.raises(ValueError, match=r"bps_products: expected \(6, 64\), a row per row of bps, got \(6, 60\)"):
            pem(**kw, bps_products=products[..., :60])
        with pytest.raises(ValueError, match="bps_products: given, but bps is None"):
            pem(**{**kw, "bps": None}, bps_products=products)
    with pytest.raises(ValueError, match="bps_products: only in evaluation without gradients"):
        pem(**kw, bps_products=products)


def test_the_packed_contact_classifier_keeps_its_parts_not_its_hidden_layer():
    """In training, φ_c2 keeps for backward the entity part (M, H) and the side parts (B, S, H)
    of its first layer, not the (M, S, H) activations that they sum to."""
    torch.manual_seed(0)
    B, N, S, H = 3, 4, 2, 8
    clf = ContactClassifier(6, 4, hidden=H).train()
    mask = torch.tensor([[True, True, False, False], [True, False, False, False], [True] * 4])
    M = int(mask.sum()) + B  # the real objects and the humans
    shapes = []

    def pack(t):
        shapes.append(tuple(t.shape))
        return t

    features = torch.randn(B, N + 1, 6, requires_grad=True)
    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        logits = clf(features, torch.randn(B, N + 1, 4), torch.tensor([[0, 1]] * B), mask)
    assert (M, H) in shapes and (B, S, H) in shapes
    assert all(math.prod(s) < M * S * H for s in shapes), shapes
    # and the plain nn.Sequential path (packing off) does keep them, so the check can fail
    shapes.clear()
    clf.pack_objects = False
    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        clf(features, torch.randn(B, N + 1, 4), torch.tensor([[0, 1]] * B), mask)
    assert any(math.prod(s) >= B * S * (N + 1) * H for s in shapes)
    logits[torch.isfinite(logits)].sum().backward()
    assert features.grad is not None and torch.isfinite(features.grad).all()
