"""The graph GRU: dense message passing equals PyG's EdgeConv; whole-window encoding equals stepping."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from omm_pem import GraphGRU, complete_graph_edge_index, edge_messages


@st.composite
def graphs(draw):
    B, T, E = draw(st.integers(1, 3)), draw(st.integers(1, 4)), draw(st.integers(1, 6))
    g = torch.Generator().manual_seed(draw(st.integers(0, 2**16)))
    mask = torch.rand(B, E, generator=g) < 0.7
    mask[:, -1] = True  # the human node is always real
    return torch.randn(B, T, E, 5, generator=g), mask


def pair(seed=0):
    torch.manual_seed(seed)
    dense = GraphGRU(5, 7, message="dense")
    pyg = GraphGRU(5, 7, message="pyg")
    pyg.load_state_dict(dense.state_dict())
    return dense, pyg


@given(graphs())
def test_dense_messages_equal_pyg_edgeconv(data):
    v, mask = data
    dense, pyg = pair()
    assert torch.equal(dense.messages(v, mask), pyg.messages(v, mask))
    a, ha = dense.encode(v, mask)
    b, hb = pyg.encode(v, mask)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    torch.testing.assert_close(ha, hb, rtol=0, atol=0)


@given(graphs(), st.booleans())
def test_written_backward_of_the_messages_equals_autograds(data, broadcast):
    """The messages' written-out backward pass gives autograd's gradient (to rounding; it sums in
    another order) and the same messages bit for bit; padded nodes and lone nodes get no gradient
    from the messages they do not receive."""
    v, mask = data
    node_mask = mask[:, None] if broadcast else mask[:, None].expand(v.shape[:-1])  # as GraphGRU passes it
    x, y = v.clone().requires_grad_(True), v.clone().requires_grad_(True)
    a = edge_messages(x, node_mask, written_backward=False)
    b = edge_messages(y, node_mask)
    assert torch.equal(a, b) and b.grad_fn.name() == "_EdgeMessagesBackward"
    seed = torch.randn(a.shape, generator=torch.Generator().manual_seed(3))
    (a * seed).sum().backward()
    (b * seed).sum().backward()
    torch.testing.assert_close(y.grad, x.grad, rtol=1e-5, atol=1e-5)
    lone = mask.sum(-1) < 2  # graphs with one real node: nobody sends or receives
    assert not y.grad[lone].any() and not y.grad.transpose(1, 2)[~mask].any()


def test_written_backward_is_used_only_for_gradients():
    v = torch.randn(2, 3, 4, 5, requires_grad=True)
    mask = torch.tensor([[True, True, False, True], [True, False, False, True]])[:, None]
    assert edge_messages(v, mask).grad_fn.name() == "_EdgeMessagesBackward"
    assert edge_messages(v, mask, written_backward=False).grad_fn.name() != "_EdgeMessagesBackward"
    with torch.no_grad():
        assert edge_messages(v, mask).grad_fn is None


def test_written_backward_works_under_torch_func():
    """torch.func.grad and vmap (per-sample gradients) go through the written backward pass too."""
    v = torch.randn(2, 3, 4, 5)
    mask = torch.tensor([[True, True, False, True], [True, False, False, True]])[:, None]

    def loss(x, m, written=True):
        return edge_messages(x, m, written_backward=written).square().sum()

    per_sample = torch.func.vmap(torch.func.grad(loss))(v, mask)
    reference = torch.stack([torch.func.grad(loss)(x, m, False) for x, m in zip(v, mask, strict=True)])
    torch.testing.assert_close(per_sample, reference)
    torch.testing.assert_close(torch.func.grad(loss)(v, mask), reference)


@given(graphs(), st.booleans())
def test_whole_window_encoding_equals_stepping(data, packed):
    """encode over the window equals stepping one step at a time, on every slot or on the real
    nodes only (``rows``); padded slots are zeros either way."""
    v, mask = data
    gru, _ = pair()
    out, last = gru.encode(v, mask)
    h = gru.initial_state(gru.messages(v[:, 0], mask))
    rows = GraphGRU.real_rows(mask) if packed else None
    steps = []
    for t in range(v.shape[1]):
        h = gru.step(v[:, t], mask, h, rows)
        steps.append(h)
    torch.testing.assert_close(torch.stack(steps, 1), out, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(h, last, rtol=1e-5, atol=1e-6)
    assert not h[~mask].any()


@pytest.mark.parametrize("written", ["lean", "recompute"])
@given(data=graphs(), pack=st.booleans())
def test_written_gru_backward_changes_neither_outputs_nor_gradients(written, data, pack):
    """``lean=True`` (four gates kept per step) and ``recompute=True`` (only the GRU's inputs and
    outputs kept) against ``nn.GRU`` (``lean=False``): the outputs equal (bit for bit where the
    forward pass is PyTorch's own GRU, recomputing), the gradients of the inputs and parameters
    equal to rounding, and never more kept for the backward pass."""
    v, mask = data
    torch.manual_seed(1)
    plain = GraphGRU(5, 7, pack_nodes=pack, lean=False)
    other = GraphGRU(5, 7, pack_nodes=pack, lean=written == "lean", recompute=written == "recompute")
    other.load_state_dict(plain.state_dict())
    x, y = v.clone().requires_grad_(True), v.clone().requires_grad_(True)
    (a, ha), (b, hb) = plain.encode(x, mask), other.encode(y, mask)
    if written == "recompute":
        assert torch.equal(a, b) and torch.equal(ha, hb)
    _same_encodings((b, hb), (a, ha), (y, other), (x, plain), grad_rtol=1e-5, grad_atol=1e-6)
    assert _held(other, y, mask) <= _held(plain, x, mask)  # how much less: tests/test_gru_recompute.py


def _same_encodings(got, want, got_from, want_from, grad_rtol=1e-4, grad_atol=1e-5):
    """Two ``encode`` results (g, last state) equal to rounding, and so are the gradients of one loss
    on each with respect to the input v and the GraphGRU's parameters (``*_from``: (v, gru))."""
    (a, ha), (b, hb) = got, want
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(ha, hb, rtol=1e-5, atol=1e-6)
    (a.square().sum() + ha.sum()).backward()
    (b.square().sum() + hb.sum()).backward()
    torch.testing.assert_close(got_from[0].grad, want_from[0].grad, rtol=grad_rtol, atol=grad_atol)
    for p, q in zip(got_from[1].parameters(), want_from[1].parameters(), strict=True):
        torch.testing.assert_close(p.grad, q.grad, rtol=grad_rtol, atol=grad_atol)


def _held(gru: GraphGRU, v: torch.Tensor, mask: torch.Tensor) -> int:
    """Values that ``gru.encode`` keeps for the backward pass, each storage once, parameters not."""
    params = {p.untyped_storage().data_ptr() for p in gru.parameters()}
    kept = {}

    def pack(t):
        storage = t.untyped_storage()
        if storage.data_ptr() not in params:
            kept[storage.data_ptr()] = storage.nbytes() // t.element_size()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        gru.encode(v, mask)
    return sum(kept.values())


def test_lean_gru_runs_only_where_it_keeps_less():
    """``lean`` applies in training with gradients: in evaluation or without gradients the GRU is
    ``nn.GRU``'s forward pass, and the lean path keeps less than ``nn.GRU`` for the same window."""
    torch.manual_seed(0)
    v, mask = torch.randn(3, 6, 4, 5, requires_grad=True), torch.ones(3, 4, dtype=torch.bool)
    lean, plain = GraphGRU(5, 7), GraphGRU(5, 7, lean=False)
    plain.load_state_dict(lean.state_dict())
    assert _held(lean, v, mask) < _held(plain, v, mask)
    with torch.no_grad():
        assert torch.equal(lean.encode(v, mask)[0], plain.encode(v, mask)[0])
    lean.eval(), plain.eval()
    assert torch.equal(lean.encode(v, mask)[0], plain.encode(v, mask)[0])


def test_gradients_under_torch_func_equal_autograds():
    """torch.func.grad and vmap (per-sample gradients) through a training GraphGRU: the written GRU
    passes step aside for ``nn.GRU`` there, so the transforms work and give autograd's gradients
    (vmap every slot: packing the real nodes has a data-dependent size, which vmap cannot batch)."""
    torch.manual_seed(0)
    v, mask = torch.randn(3, 4, 4, 5), torch.tensor([[True, True, False, True]] * 3)
    for lean, recompute in ((True, False), (False, True)):
        gru = GraphGRU(5, 7, lean=lean, recompute=recompute, pack_nodes=False)

        def loss(x, m, gru=gru):
            return gru.encode(x, m)[0].square().sum()

        x = v.clone().requires_grad_(True)
        loss(x, mask).backward()
        torch.testing.assert_close(torch.func.grad(loss)(v, mask), x.grad, rtol=1e-5, atol=1e-6)
        per_sample = torch.func.vmap(torch.func.grad(loss))(v[:, None], mask[:, None])
        torch.testing.assert_close(per_sample[:, 0], x.grad, rtol=1e-5, atol=1e-6)


def test_packed_encoding_keeps_only_indices_to_put_the_rows_back():
    """Putting the real nodes' rows back into every slot keeps only their indices for the backward
    pass, not the (R, T, H) outputs of the real nodes (``nn.GRU`` itself keeps its steps' (R, H)
    tensors, none of that size)."""
    torch.manual_seed(0)
    B, T, E, H = 2, 5, 4, 7
    mask = torch.tensor([[True, False, True, True], [False, True, False, True]])
    v = torch.randn(B, T, E, 5, requires_grad=True)
    gru = GraphGRU(5, H, lean=False)
    sizes = []
    with torch.autograd.graph.saved_tensors_hooks(lambda t: sizes.append(t.numel()) or t, lambda t: t):
        out, _ = gru.encode(v, mask)
    assert out.grad_fn is not None and int(mask.sum()) * T * H not in sizes


def test_packed_encoding_gathers_the_real_rows_once_step_major():
    """The packed, lean training pass takes the real nodes' messages with one gather, already in
    the step-major order the GRU reads (no transposed copy of the messages, no second copy of the
    gathered rows), and puts the outputs back in (B, T, E, H) order: the heads' rows are a view."""
    from torch.utils._python_dispatch import TorchDispatchMode
    from torch.utils._pytree import tree_flatten

    torch.manual_seed(0)
    B, T, E, C = 2, 5, 4, 5
    mask = torch.tensor([[True, False, True, True], [False, True, False, True]])
    R = int(mask.sum())
    v = torch.randn(B, T, E, C, requires_grad=True)
    gru = GraphGRU(C, 7)
    made = []

    class Fresh(TorchDispatchMode):  # the element counts of the tensors each operator allocates
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            given = {t.untyped_storage().data_ptr() for t in tree_flatten((args, kwargs))[0]
                     if isinstance(t, torch.Tensor)}
            out = func(*args, **(kwargs or {}))
            made.extend(t.numel() for t in tree_flatten(out)[0]
                        if isinstance(t, torch.Tensor) and t.untyped_storage().data_ptr() not in given)
            return out

    with Fresh():
        gru.messages(v, mask)
    messages, made = made, []
    with Fresh():
        out, _ = gru.encode(v, mask)
    assert made.count(R * T * 2 * C) == 1  # the gather
    assert made.count(B * T * E * 2 * C) == messages.count(B * T * E * 2 * C)  # no transposed copy
    assert out.shape == (B, T, E, 7) and out.is_contiguous()


@given(graphs(), st.integers(0, 3), st.booleans())
def test_outputs_from_a_step_are_those_of_the_whole_window(data, first, pack):
    """``outputs_from`` returns the whole window's g from that step on, the same last state, and the
    same gradients as taking those steps from the whole window's g."""
    v, mask = data
    first = min(first, v.shape[1] - 1)
    gru = GraphGRU(5, 7, pack_nodes=pack)
    x, y = v.clone().requires_grad_(True), v.clone().requires_grad_(True)
    (a, ha), (b, hb) = gru.encode(x, mask), gru.encode(y, mask, outputs_from=first)
    torch.testing.assert_close(b, a[:, first:], rtol=0, atol=0)
    torch.testing.assert_close(hb, ha, rtol=0, atol=0)
    (a[:, first:].square().sum() + ha.sum()).backward()
    (b.square().sum() + hb.sum()).backward()
    torch.testing.assert_close(y.grad, x.grad, rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match="outputs_from"):
        gru.encode(v, mask, outputs_from=v.shape[1])


@given(graphs(), st.integers(1, 400))
def test_blocks_of_steps_change_neither_outputs_nor_gradients(data, budget):
    """With a small STEP_BLOCK_BYTES the packed encoding runs the GRU in several blocks of steps:
    the same outputs and gradients as every slot in one block."""
    from omm_pem import gru_recompute

    v, mask = data
    gru, _ = pair()
    plain = GraphGRU(5, 7, pack_nodes=False)
    plain.load_state_dict(gru.state_dict())
    x, y = v.clone().requires_grad_(True), v.clone().requires_grad_(True)
    (b, hb) = plain.encode(y, mask)
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(gru_recompute, "STEP_BLOCK_BYTES", budget)
        got = gru.encode(x, mask)
    _same_encodings(got, (b, hb), (x, gru), (y, plain))


@given(graphs())
def test_packed_nodes_equal_every_slot(data):
    """The fast path (GRU over the real nodes only) against the plain one (every slot), with
    gradients: same outputs, zeros on padded slots, same parameter gradients."""
    v, mask = data
    gru, _ = pair()
    plain = GraphGRU(5, 7, pack_nodes=False)
    plain.load_state_dict(gru.state_dict())
    (a, ha), (b, hb) = gru.encode(v, mask), plain.encode(v, mask)
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(ha, hb, rtol=1e-5, atol=1e-6)
    assert torch.equal(a[~mask[:, None].expand_as(a[..., 0])], torch.zeros_like(a[~mask[:, None].expand_as(a[..., 0])]))
    (a.square().sum() + ha.sum()).backward()
    (b.square().sum() + hb.sum()).backward()
    for p, q in zip(gru.parameters(), plain.parameters(), strict=True):
        torch.testing.assert_close(p.grad, q.grad, rtol=1e-4, atol=1e-5)


@given(graphs(), st.randoms(use_true_random=False))
def test_permuting_object_slots_permutes_the_output(data, rnd):
    v, mask = data
    gru, _ = pair()
    E = v.shape[2]
    objects = list(range(E - 1))
    rnd.shuffle(objects)
    perm = torch.tensor(objects + [E - 1])
    out, _ = gru.encode(v, mask)
    out_p, _ = gru.encode(v[:, :, perm], mask[:, perm])
    torch.testing.assert_close(out_p, out[:, :, perm], rtol=1e-5, atol=1e-6)


@given(graphs())
def test_padded_slots_change_nothing_real(data):
    v, mask = data
    gru, _ = pair()
    out, _ = gru.encode(v, mask)
    poisoned = torch.where(mask[:, None, :, None], v, torch.full_like(v, 1e6))
    out_p, _ = gru.encode(poisoned, mask)
    assert torch.equal(out_p, out)
    padded = out[~mask[:, None].expand_as(out[..., 0])]
    assert torch.equal(padded, torch.zeros_like(padded))


@given(st.lists(st.lists(st.booleans(), min_size=4, max_size=4), min_size=1, max_size=4))
def test_edge_index_is_b_disjoint_complete_graphs(rows):
    mask = torch.tensor(rows)
    B, E = mask.shape
    src, dst = complete_graph_edge_index(mask)
    n = mask.sum(1)
    assert src.numel() == int((n * (n - 1)).sum())
    assert not (src == dst).any()
    assert torch.equal(src // E, dst // E)  # never across graphs
    flat = mask.flatten()
    assert flat[src].all() and flat[dst].all()
    pairs = set(zip(src.tolist(), dst.tolist(), strict=True))
    for b in range(B):
        real = [b * E + j for j in range(E) if mask[b, j]]
        assert all((i, j) in pairs for i in real for j in real if i != j)


def test_bad_input_names_the_argument():
    gru = GraphGRU(5, 7)
    with pytest.raises(ValueError, match="v: expected shape"):
        gru.encode(torch.randn(2, 3, 5), torch.ones(2, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="node_mask: expected a bool"):
        gru.encode(torch.randn(2, 3, 4, 5), torch.ones(2, 4))
    with pytest.raises(ValueError, match="node_mask: expected shape"):
        gru.encode(torch.randn(2, 3, 4, 5), torch.ones(2, 5, dtype=torch.bool))
    with pytest.raises(ValueError, match="message"):
        GraphGRU(5, 7, message="sparse")
