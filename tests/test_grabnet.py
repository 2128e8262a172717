"""The refiner Φ: object-centric, translation-equivariant, batch statistics over valid rows only."""

from __future__ import annotations

import collections
import copy

import pytest
import torch
from aten_calls import AtenCalls
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.nn import functional as F

from omm_pem import GrabNetRefiner, Skeleton
from omm_pem.grabnet import MaskedBatchNorm1d, ResBlock

SKEL = Skeleton.kit_mmm()


def make_phi(centre="xyz", seed=0, **kw):
    torch.manual_seed(seed)
    return GrabNetRefiner(53, 3, 4, SKEL.arm_index, bps_size=8, fingers=19, hidden=16, width=16, centre=centre, **kw)


def assert_the_same_step(module, reference, result, expected):
    """A training step of ``module`` gave what ``reference``'s gave, bit for bit: the output and
    every gradient (``result`` and ``expected``: (output, gradients)), and the two modules' buffers
    (the BatchNorms' running statistics) after it."""
    (out, grads), (want, want_grads) = result, expected
    assert torch.equal(out, want)
    for a, b in zip(grads, want_grads, strict=True):
        assert torch.equal(a, b)
    for (name, a), b in zip(module.named_buffers(), reference.buffers(), strict=True):
        assert torch.equal(a, b), name


def inputs(R=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(R, 53, 3, generator=g) * 30, torch.randn(R, 4, 3, generator=g) * 10 + 40,
            torch.rand(R, 8, generator=g), torch.randint(2, (R,), generator=g))


@given(st.lists(st.floats(-500, 500), min_size=3, max_size=3), st.booleans(), st.integers(0, 100))
def test_translation_moves_the_refined_arm_by_the_same_vector(shift, training, seed):
    phi = make_phi().train(training)
    context, markers, bps, side = inputs(seed=seed)
    v = torch.tensor(shift)
    a = phi(context, markers, bps, side)
    b = phi(context + v, markers + v, bps, side)
    A = SKEL.num_arm_joints
    moved = (a[:, : A * 3].view(-1, A, 3) + v).flatten(1)
    torch.testing.assert_close(b[:, : A * 3], moved, rtol=1e-5, atol=1e-3)
    torch.testing.assert_close(b[:, A * 3 :], a[:, A * 3 :], rtol=1e-5, atol=1e-4)


def test_horizontal_centring_is_equivariant_to_horizontal_shifts_only():
    phi = make_phi("horizontal").eval()
    context, markers, bps, side = inputs()
    a = phi(context, markers, bps, side)
    v = torch.tensor([30.0, -12.0, 0.0])
    b = phi(context + v, markers + v, bps, side)
    torch.testing.assert_close(b[:, :27].view(-1, 9, 3), a[:, :27].view(-1, 9, 3) + v, rtol=1e-5, atol=1e-3)
    up = torch.tensor([0.0, 0.0, 50.0])
    c = phi(context + up, markers + up, bps, side)
    assert not torch.allclose(c[:, :27].view(-1, 9, 3), a[:, :27].view(-1, 9, 3) + up, atol=1e-2)


def test_arm_joints_of_the_context_are_ignored():
    phi = make_phi().eval()
    context, markers, bps, side = inputs()
    noisy = context.clone()
    noisy[:, SKEL.arm_index.flatten()] = 1e6
    assert torch.equal(phi(context, markers, bps, side), phi(noisy, markers, bps, side))


def test_masked_batch_norm_uses_valid_rows_only():
    torch.manual_seed(0)
    bn, ref = MaskedBatchNorm1d(5), torch.nn.BatchNorm1d(5)
    x = torch.randn(10, 5)
    valid = torch.tensor([1, 1, 0, 1, 0, 1, 1, 0, 1, 1], dtype=torch.bool)
    out = bn(x, valid)
    torch.testing.assert_close(out[valid], ref(x[valid]))
    torch.testing.assert_close(bn.running_mean, ref.running_mean)
    torch.testing.assert_close(bn.running_var, ref.running_var)
    garbage = x.clone()
    garbage[~valid] = 1e4
    torch.testing.assert_close(MaskedBatchNorm1d(5)(garbage, valid)[valid], out[valid])


def test_output_size_and_bps_switch():
    assert make_phi().out_features == 9 * 3 + 19
    phi = GrabNetRefiner(15, 3, 1, Skeleton.bimacs(dims=3).arm_index, bps_size=0, hidden=8, width=8).eval()
    out = phi(torch.randn(3, 15, 3), torch.randn(3, 1, 3), None, torch.tensor([0, 1, 1]))
    assert out.shape == (3, 2 * 3)


def test_parameter_count_matches_the_reference_table():
    phi = GrabNetRefiner(53, 3, 4, SKEL.arm_index, bps_size=512, fingers=19, hidden=128, width=256)
    count = sum(p.numel() for p in phi.parameters())
    assert abs(count - 0.706e6) / 0.706e6 < 0.01, count  # grabnet_bps.md §4.8: 0.706 M


def test_bad_input_names_the_argument():
    phi = make_phi()
    context, markers, bps, side = inputs()
    with pytest.raises(ValueError, match="context: expected"):
        phi(context[:, :50], markers, bps, side)
    with pytest.raises(ValueError, match="markers: expected"):
        phi(context, markers[:, :3], bps, side)
    with pytest.raises(ValueError, match="bps: expected"):
        phi(context, markers, None, side)
    with pytest.raises(ValueError, match="side: expected a long"):
        phi(context, markers, bps, side.float())
    with pytest.raises(ValueError, match="centre"):
        make_phi("polar")


@pytest.mark.parametrize("momentum", [0.1, None])
def test_masked_batch_norm_fused_path_matches_weighted_path(momentum):
    """Without row weights training takes the fused kernel; all-ones weights take the weighted
    path; outputs, gradients and running statistics agree (``momentum=None``: the cumulative
    average, over two batches)."""
    torch.manual_seed(1)
    fused, weighted = MaskedBatchNorm1d(6, momentum=momentum), MaskedBatchNorm1d(6, momentum=momentum)
    for _ in range(2):
        x = torch.randn(12, 6, requires_grad=True)
        out_f = fused(x)
        out_w = weighted(x, torch.ones(12))
        torch.testing.assert_close(out_f, out_w)
        (grad_f,) = torch.autograd.grad((out_f * torch.arange(6.0)).sum(), x)
        (grad_w,) = torch.autograd.grad((out_w * torch.arange(6.0)).sum(), x)
        torch.testing.assert_close(grad_f, grad_w)
        torch.testing.assert_close(fused.running_mean, weighted.running_mean)
        torch.testing.assert_close(fused.running_var, weighted.running_var)
    assert int(weighted.num_batches_tracked) == 2
    untracked = MaskedBatchNorm1d(6, track_running_stats=False)  # batch statistics, nothing to update
    torch.testing.assert_close(untracked(x, torch.ones(12)), out_f)
    one = MaskedBatchNorm1d(6)
    torch.testing.assert_close(one(x[:1]), one.bias.expand(1, 6))  # a single row: the bias
    assert torch.equal(one.running_mean, torch.zeros(6))


@settings(max_examples=25, deadline=None)
@given(st.integers(2, 40), st.sampled_from([torch.float32, torch.float64]), st.sampled_from([0.1, None]),
       st.booleans(), st.booleans(), st.integers(0, 2**16))
def test_a_lean_inner_layer_is_autograds_bit_for_bit_and_keeps_two_tensors_less(rows, dtype, momentum, affine,
                                                                                  tracked, seed):
    """``ResBlock(lean=True)`` keeps fc1's output alone for its inner layer and takes the activation
    and fc2's output again in the backward pass: over two training steps the outputs, the gradients
    of the input and of every parameter, and the running statistics equal the plain block's bit for
    bit, and exactly an (R, hidden) and an (R, Fout) tensor fewer bytes are kept for backward."""
    torch.manual_seed(seed)
    hidden, out = 5, 7
    plain = ResBlock(9, out, hidden, lean=False).to(dtype)
    for bn in (plain.bn1, plain.bn2):
        bn.momentum = momentum
        if not affine:
            bn.weight = bn.bias = None
        if not tracked:
            bn.track_running_stats = False
            bn.running_mean = bn.running_var = bn.num_batches_tracked = None
    lean = copy.deepcopy(plain)
    lean.lean = True
    x = torch.randn(rows, 9, dtype=dtype, requires_grad=True)

    def step(block):
        weights = {p.data_ptr() for p in block.parameters()}
        kept = {}  # the (R, ·) tensors kept, other than the weights, by memory

        def pack(t):
            if t.data_ptr() not in weights and t.dim() == 2 and t.shape[0] == rows:
                kept[t.data_ptr()] = tuple(t.shape)
            return t

        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            y = block(x)
        grads = torch.autograd.grad(y.square().sum(), [x, *block.parameters()])
        return y, grads, collections.Counter(kept.values())

    for _ in range(2):
        y, grads, kept = step(plain)
        lean_y, lean_grads, lean_kept = step(lean)
        assert_the_same_step(lean, plain, (lean_y, lean_grads), (y, grads))
        assert kept - lean_kept == collections.Counter({(rows, hidden): 1, (rows, out): 1})
        assert not lean_kept - kept


def test_a_lean_block_runs_as_the_plain_one_with_row_weights_or_without_gradients():
    """The lean inner layer serves the fused statistics in training with gradients only: with row
    weights (the weighted statistics) a lean block keeps what the plain one keeps, and without
    gradients, or in evaluation, it computes what the plain one computes."""
    torch.manual_seed(3)
    plain = ResBlock(6, 4, 3, lean=False)
    lean = copy.deepcopy(plain)
    lean.lean = True
    x, weight = torch.randn(10, 6, requires_grad=True), (torch.arange(10) % 4 > 0).float()

    def kept(block):
        sizes = []
        with torch.autograd.graph.saved_tensors_hooks(lambda t: sizes.append(t.untyped_storage().nbytes()) or t,
                                                      lambda t: t):
            block(x, weight)
        return sorted(sizes)

    assert kept(lean) == kept(plain)
    with torch.no_grad():
        assert torch.equal(lean(x), plain(x))
    lean.eval(), plain.eval()
    assert torch.equal(lean(x), plain(x))


def test_resblock_column_blocks_equal_the_concatenation():
    """ResBlock([x, (table, index), e]) is ResBlock(cat[x, table[index], e]), with and without
    gradients, gradients included: the blocks only change how the first products are taken."""
    torch.manual_seed(2)
    block = ResBlock(9, 5, 4)
    x, e = torch.randn(6, 3, requires_grad=True), torch.randn(6, 4, requires_grad=True)
    table, index = torch.randn(3, 2, requires_grad=True), torch.tensor([2, 0, 0, 1, 2, 2])
    split = block([x, (table, index), e])
    joined = block(torch.cat([x, table[index], e], -1))
    torch.testing.assert_close(split, joined)
    with torch.no_grad():
        torch.testing.assert_close(block([x, (table, index), e]), joined)
        torch.testing.assert_close(block([x, table[index], e]), joined)
    wrt = [x, e, table, block.fc1.weight, block.skip.weight]
    grads = torch.autograd.grad(split.square().sum(), wrt)
    ref = torch.autograd.grad(joined.square().sum(), wrt)
    for a, b in zip(grads, ref, strict=True):
        torch.testing.assert_close(a, b)
    with pytest.raises(ValueError, match="x: expected 9 input columns in all, got 7"):
        block([x, e])


def test_refiner_bps_table_equals_the_repeated_rows():
    """A BPS table with an index gives the refined arms, the BatchNorm running statistics and the
    gradients of the same BPS repeated row by row, in training (with and without a row mask) and
    in evaluation."""
    torch.manual_seed(3)
    skel = Skeleton.kit_mmm(fingers=False)
    R, U, P = 12, 4, 16
    index = torch.tensor([0, 0, 1, 1, 1, 3, 3, 2, 0, 3, 3, 3])
    args = (torch.randn(R, 53, 3), torch.randn(R, 4, 3))
    table, side = torch.rand(U, P), torch.randint(0, 2, (R,))
    for row_weight in (None, (torch.arange(R) % 3 > 0)):
        phi = GrabNetRefiner(53, 3, 4, skel.arm_index, bps_size=P)
        ref = copy.deepcopy(phi)
        out = phi(*args, table, side, row_weight=row_weight, bps_index=index)
        want = ref(*args, table[index], side, row_weight=row_weight)
        torch.testing.assert_close(out, want)
        for a, b in zip(phi.buffers(), ref.buffers(), strict=True):
            torch.testing.assert_close(a, b)
        grads = torch.autograd.grad(out.square().sum(), list(phi.parameters()))
        ref_grads = torch.autograd.grad(want.square().sum(), list(ref.parameters()))
        for a, b in zip(grads, ref_grads, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)
        phi.eval(), ref.eval()
        with torch.no_grad():
            torch.testing.assert_close(phi(*args, table, side, bps_index=index), ref(*args, table[index], side))
    with pytest.raises(ValueError, match="bps_index: expected 12 rows like context, got 3"):
        phi(*args, table, side, bps_index=index[:3])


@settings(max_examples=25, deadline=None)
@given(st.sampled_from(["xyz", "horizontal", "none"]), st.booleans(), st.booleans(), st.booleans(),
       st.integers(0, 2**16))
def test_a_pose_table_equals_the_pose_repeated_per_row(centre, table, masked, recompute, seed):
    """Rows that refine one pose (``context_index``) give the refined arms, the running statistics
    and the gradients (the poses', the markers' and every weight's) of that pose repeated row by
    row, in training (with and without a row mask, a BPS table, recomputation) and in evaluation.
    In float64: the two sum their products in different orders, and some weight gradients are sums
    that BatchNorm's backward pass makes cancel, whose float32 rounding would differ between them."""
    g = torch.Generator().manual_seed(seed)
    R, U, P = 10, 3, 8
    index = torch.randint(0, U, (R,), generator=g)
    f64 = dict(generator=g, dtype=torch.float64)
    poses = torch.randn(U, 53, 3, **f64) * 30  # the scales of inputs()
    markers = torch.randn(R, 4, 3, **f64) * 10 + 40
    side = torch.randint(0, 2, (R,), generator=g)
    bps = torch.rand(U if table else R, P, **f64)
    extra = {"bps_index": index} if table else {}
    row_weight = (torch.arange(R) % 3 > 0) if masked else None
    phi = make_phi(centre, seed=seed % 7, recompute=recompute).double().train()
    ref = copy.deepcopy(phi)
    results = []
    for model, pose_index in ((phi, index), (ref, None)):
        context, obj = poses.clone().requires_grad_(True), markers.clone().requires_grad_(True)
        rows = context if pose_index is not None else context[index]
        out = model(rows, obj, bps, side, row_weight=row_weight, context_index=pose_index, **extra)
        weight = torch.randn(out.shape, generator=torch.Generator().manual_seed(seed), dtype=out.dtype)
        results.append((out, torch.autograd.grad((out * weight).sum(), [context, obj, *model.parameters()])))
    (out, grads), (want, want_grads) = results
    torch.testing.assert_close(out, want)
    for a, b in zip(grads, want_grads, strict=True):
        torch.testing.assert_close(a, b)
    for a, b in zip(phi.buffers(), ref.buffers(), strict=True):  # the statistics of the same values
        torch.testing.assert_close(a, b)
    phi.eval(), ref.eval()
    with torch.no_grad():
        torch.testing.assert_close(phi(poses, markers, bps, side, context_index=index, **extra),
                                   ref(poses[index], markers, bps, side, **extra))


def test_a_pose_table_takes_the_products_with_the_pose_once_per_pose():
    """With ``context_index`` the first-layer products read the J·D pose columns once per pose (U
    rows) and the D centroid columns once per row, instead of the J·D columns once per row (R)."""
    from omm_pem.bench import flop_counter  # FlopCounterMode, also counting the in-place addmm_

    R, U, J, D = 12, 3, 53, 3
    phi = make_phi().train()
    context, markers, bps, side = inputs(R)
    index = torch.arange(R) % U

    def flops(*args, **kw):
        with flop_counter() as counter:
            phi(*args, **kw)
        return counter.get_total_flops()

    rows = flops(context[index], markers, bps, side)
    table = flops(context[:U], markers, bps, side, context_index=index)
    outputs = 2 * (16 + 16)  # fc1 and skip of both blocks read X0: hidden + width each
    assert rows - table == 2 * (R - U) * J * D * outputs - 2 * R * D * outputs


def test_the_centroid_columns_join_the_plain_blocks_product():
    """A layer over a pose table and plain columns takes the pose table's product and one product of
    the plain columns with the D centroid columns appended: no (R, D) x (D, out) product of its own,
    whose weight gradient, a (D, R) x (R, out) product, runs far below the matrix rate. The output
    and every gradient are those of the layer over the joined rows (float64)."""
    from omm_pem.grabnet import CentredPose, _linear, _rows

    g = torch.Generator().manual_seed(0)
    R, U, J, D, F = 9, 4, 5, 3, 4  # no size but D is 3
    keep = torch.tensor([True, False, True, True, False])
    layer = torch.nn.Linear(J * D + F, 6).double()
    poses = torch.randn(U, J, D, generator=g, dtype=torch.float64, requires_grad=True)
    table = torch.where(keep[:, None], poses, 0.0).flatten(1)  # as Φ builds it: the arms zeroed
    centroid = torch.randn(R, D, generator=g, dtype=torch.float64, requires_grad=True)
    plain = torch.randn(R, F, generator=g, dtype=torch.float64, requires_grad=True)
    index = torch.randint(0, U, (R,), generator=g)
    pose = CentredPose(table, index, centroid, keep)

    def matmul_shapes(calls):  # the 2-D operands' shapes of each matrix product
        return [[tuple(t.shape) for t in c.args if isinstance(t, torch.Tensor) and t.dim() == 2] for c in calls
                if c.func._overloadpacket in (torch.ops.aten.mm, torch.ops.aten.addmm, torch.ops.aten.addmm_)]

    leaves = [poses, centroid, plain, *layer.parameters()]
    with AtenCalls() as calls:
        out = _linear(layer, [pose, plain])
        forward = matmul_shapes(calls.seen)
        grads = torch.autograd.grad(out.square().sum(), leaves, retain_graph=True)
    products = matmul_shapes(calls.seen)
    want = layer(torch.cat([_rows(pose), plain], dim=-1))
    torch.testing.assert_close(out, want)
    for a, b in zip(grads, torch.autograd.grad(want.square().sum(), leaves), strict=True):
        torch.testing.assert_close(a, b)
    assert len(forward) == 2  # the pose table's product and the plain columns' (centroid included)
    assert not [p for p in products if D in {n for shape in p for n in shape}], products


def test_the_centroid_columns_are_joined_once_for_all_first_layers():
    """Φ's four first layers (fc1 and skip of both blocks) read the same plain blocks: the join of
    the first of them (here the normalised BPS, P columns) with the D centroid columns is made
    once, one (R, P + D) tensor kept for backward."""
    R, U = 12, 3
    phi = make_phi().train()
    context, markers, bps, side = inputs(R)
    with AtenCalls() as calls:
        phi(context[:U], markers, bps, side, context_index=torch.arange(R) % U)
    widths = [tuple(c.out.shape) for c in calls.seen if c.func is torch.ops.aten.cat.default]
    assert widths.count((R, 8 + 3)) == 1, widths


def test_folded_evaluation_equals_the_batchnorms_and_follows_parameter_changes():
    """In evaluation without gradients Φ runs with its BatchNorms folded into the products: the same
    arms as the plain path (``fold_in_eval=False``), also after the weights or the statistics change
    (an optimiser step, a state dict loaded, a parameter or buffer assigned), and with a BPS table."""
    torch.manual_seed(4)
    phi = GrabNetRefiner(53, 3, 4, SKEL.arm_index, bps_size=16, fingers=19)
    R = 9
    args = (torch.randn(R, 53, 3), torch.randn(R, 4, 3), torch.rand(R, 16), torch.randint(0, 2, (R,)))
    opt = torch.optim.SGD(phi.parameters(), lr=0.05)

    def both():
        phi.eval()
        with torch.no_grad():
            folded = phi(*args)
            phi.fold_in_eval = False
            plain = phi(*args)
            phi.fold_in_eval = True
        return folded, plain

    for _ in range(3):
        phi.train()
        opt.zero_grad()
        phi(*args).square().mean().backward()
        opt.step()
        folded, plain = both()
        assert torch.isfinite(plain).all()
        torch.testing.assert_close(folded, plain, rtol=1e-5, atol=1e-5)
    other = GrabNetRefiner(53, 3, 4, SKEL.arm_index, bps_size=16, fingers=19)
    phi.load_state_dict(other.state_dict())
    folded, plain = both()
    torch.testing.assert_close(folded, plain, rtol=1e-5, atol=1e-5)
    phi.block2.fc2.weight = torch.nn.Parameter(torch.randn_like(phi.block2.fc2.weight))  # assigned, not copied
    phi.block1.bn1.running_var = torch.rand_like(phi.block1.bn1.running_var) + 0.5
    folded, plain = both()
    torch.testing.assert_close(folded, plain, rtol=1e-5, atol=1e-5)
    table, index = torch.rand(3, 16), torch.randint(0, 3, (R,))
    with torch.no_grad():
        torch.testing.assert_close(phi(*args[:2], table, args[3], bps_index=index),
                                   phi(*args[:2], table[index], args[3]), rtol=1e-5, atol=1e-5)


def test_folded_evaluation_of_a_refiner_built_under_inference_mode():
    """Tensors made under ``torch.inference_mode`` have no version counter; Φ then folds on every
    call instead of caching, and still equals the plain path."""
    with torch.inference_mode():
        torch.manual_seed(5)
        phi = GrabNetRefiner(53, 3, 4, SKEL.arm_index, bps_size=16).eval()
        args = (torch.randn(4, 53, 3), torch.randn(4, 4, 3), torch.rand(4, 16), torch.tensor([0, 1, 1, 0]))
        folded = phi(*args)
        phi.fold_in_eval = False
        torch.testing.assert_close(folded, phi(*args), rtol=1e-5, atol=1e-5)


def test_folded_evaluation_follows_a_move_to_another_dtype():
    torch.manual_seed(6)
    phi = GrabNetRefiner(53, 3, 4, SKEL.arm_index, bps_size=16).eval()
    args = [torch.randn(4, 53, 3), torch.randn(4, 4, 3), torch.rand(4, 16), torch.tensor([0, 1, 1, 0])]
    with torch.no_grad():
        phi(*args)  # folds in float32
        phi.double()
        args[:3] = [a.double() for a in args[:3]]
        folded = phi(*args)
        phi.fold_in_eval = False
        assert folded.dtype == torch.float64
        torch.testing.assert_close(folded, phi(*args))


@given(st.integers(1, 6), st.integers(1, 6), st.sampled_from([0.01, 0.2, 0.5]), st.integers(0, 2**16))
def test_leaky_relu_keeping_sign_is_pytorchs_with_a_bool_kept(rows, cols, slope, seed):
    """Outputs and gradients bit for bit those of F.leaky_relu (zeros included), and what it
    keeps for the backward pass is one bool per value."""
    from omm_pem.grabnet import _leaky_relu_keeping_sign

    torch.manual_seed(seed)
    x = torch.randn(rows, cols).mul(3).round()  # some exact zeros
    a, b = x.clone().requires_grad_(True), x.clone().requires_grad_(True)
    kept = []
    with torch.autograd.graph.saved_tensors_hooks(lambda t: kept.append(t) or t, lambda t: t):
        out = _leaky_relu_keeping_sign(a * 1.0, slope)
    ref = F.leaky_relu(b * 1.0, slope)
    assert torch.equal(out, ref)
    assert [(t.dtype, t.shape) for t in kept] == [(torch.bool, x.shape)]
    grad = torch.randn(rows, cols)
    out.backward(grad)
    ref.backward(grad)
    assert torch.equal(a.grad, b.grad)


def test_folded_bps_products_are_kept_over_a_rollout_and_follow_every_change():
    """With a BPS table in evaluation, Φ takes its products with the table once and gathers them
    (the same arms as the plain path); they are taken again when the table changes in place, when
    another table comes, or when the weights change, never reused for the wrong input."""
    torch.manual_seed(7)
    phi = GrabNetRefiner(53, 3, 4, SKEL.arm_index, bps_size=16, fingers=19)
    R = 6
    context, markers, side = torch.randn(R, 53, 3), torch.randn(R, 4, 3), torch.randint(0, 2, (R,))
    table, index = torch.rand(3, 16), torch.randint(0, 3, (R,))

    def check(table):
        phi.eval()
        with torch.no_grad():
            folded = phi(context, markers, table, side, bps_index=index)
            phi.fold_in_eval = False
            plain = phi(context, markers, table[index], side)
            phi.fold_in_eval = True
        torch.testing.assert_close(folded, plain, rtol=1e-5, atol=1e-5)
        return phi._bps_cache[4]

    first = check(table)
    assert check(table) is first  # a rollout step: the same products
    assert check(table.view(3, 16)) is first  # another view of the same memory
    table.add_(0.5)  # changed in place
    assert check(table) is not first
    assert check(torch.rand(3, 16)) is not first  # another table
    again = check(table)
    phi.train()
    opt = torch.optim.SGD(phi.parameters(), lr=0.1)
    phi(context, markers, table, side, bps_index=index).square().mean().backward()
    opt.step()  # new weights and statistics
    assert check(table) is not again
    before = phi._bps_cache
    with torch.inference_mode():  # no version counter: the rows are gathered as without a table
        check(torch.rand(3, 16))
    assert phi._bps_cache is before


@pytest.mark.parametrize("table", [False, True])
@pytest.mark.parametrize("masked", [False, True])
def test_recompute_gives_the_same_outputs_gradients_and_statistics_and_keeps_less(table, masked):
    """``recompute=True`` keeps only Φ's inputs for the backward pass and runs its blocks again
    there: the outputs, every gradient (also the inputs') and the running statistics equal the
    plain refiner's bit for bit; the statistics are updated once, not twice; and fewer bytes are
    kept for the backward pass. Both BatchNorm paths are covered: the fused one (every row counts)
    and the weighted one (a row mask; a BPS table's use counts)."""
    torch.manual_seed(4)
    skel = Skeleton.kit_mmm(fingers=False)
    R, U, P = 12, 4, 16
    index = torch.tensor([0, 0, 1, 1, 1, 3, 3, 2, 0, 3, 3, 3])
    row_weight = (torch.arange(R) % 3 > 0) if masked else None
    plain = GrabNetRefiner(53, 3, 4, skel.arm_index, bps_size=P, hidden=32, width=24).train()
    lean = copy.deepcopy(plain)
    lean.recompute = True
    context = torch.randn(R, 53, 3, requires_grad=True)
    markers, side = torch.randn(R, 4, 3), torch.randint(0, 2, (R,))
    bps = torch.rand(U, P) if table else torch.rand(R, P)
    extra = {"bps_index": index} if table else {}

    def run(phi):
        kept = []

        def pack(t):
            kept.append(t.untyped_storage().nbytes())
            return t

        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            out = phi(context, markers, bps, side, row_weight=row_weight, **extra)
        grads = torch.autograd.grad(out.square().sum(), [context, *phi.parameters()])
        return out, grads, sum(kept)

    for _ in range(2):  # the second step starts from statistics that the first updated
        out, grads, kept = run(plain)
        lean_out, lean_grads, lean_kept = run(lean)
        assert_the_same_step(lean, plain, (lean_out, lean_grads), (out, grads))
        assert lean_kept < kept / 2
    assert int(lean.block1.bn1.num_batches_tracked) == 2
    # in evaluation, and without gradients in training, nothing is recomputed: the same function
    lean.eval(), plain.eval()
    with torch.no_grad():
        assert torch.equal(lean(context, markers, bps, side, **extra), plain(context, markers, bps, side, **extra))
