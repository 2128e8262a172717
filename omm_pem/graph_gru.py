r"""A generic graph GRU over a complete graph of the real entities (eqs. 1 and 9).

Razali & Demiris, AAAI 2024. Each entity j (objects first, human last) has an encoding v_j^t; one
round of EdgeConv message passing with max aggregation (Wang et al., "Dynamic Graph CNN", 2019)
feeds a GRU:

.. math::
    g_j^t = \mathrm{GRU}\Big(\max_{j' \in \mathcal{N}(j)} [v_j^t,\ v_{j'}^t - v_j^t];\ g_j^{t-1}\Big)  \quad (9)

Eq. 1 prints the pair as ``[v_{j'}, v_j − v_{j'}]``; as in the authors' code, this module uses the
form of eq. 9 for both stages. With the identity edge function the max decomposes exactly:
``max_j' [v_j, v_j' − v_j] = [v_j, (max_{j' ≠ j} v_j') − v_j]`` (subtracting v_j is monotone, so
the rounding agrees too). The ``"dense"`` path computes it from the largest and second-largest
value per channel, O(N) per graph, and in training runs a backward pass written out for it that
keeps only the nodes of those two values (:func:`edge_messages`); the ``"pyg"`` path runs PyG's
``EdgeConv`` over an edge list and is the reference that the dense path is tested against. As with
PyG's empty max, a node without neighbours (a scene with a single real entity) receives a zero
message; padded slots send nothing and output zeros.

Messages at step t depend only on the encodings of step t, so :meth:`GraphGRU.encode` passes the
messages of a whole window in one call and runs the GRU once; :meth:`GraphGRU.step` advances one
step for autoregressive decoding.
"""

from __future__ import annotations

import torch
from torch import nn

from ._checks import check_bool_mask, check_dims
from .gru_recompute import gru_sequence

__all__ = ["GraphGRU", "complete_graph_edge_index", "edge_messages"]


def complete_graph_edge_index(node_mask: torch.Tensor) -> torch.Tensor:
    """Edges of B disjoint complete graphs over the real nodes, without self-loops.

    Node j of graph b is numbered ``b * E + j``; edges run source → target (PyG's default flow).

    Args:
        node_mask (Tensor): (B, E) bool, True for a real node.

    Returns:
        Tensor: (2, M) long edge index.

    Example:
        >>> complete_graph_edge_index(torch.tensor([[True, True, False]])).tolist()
        [[1, 0], [0, 1]]
    """
    check_bool_mask("node_mask", node_mask, 2, "(B, E)")
    B, E = node_mask.shape
    eye = torch.eye(E, dtype=torch.bool, device=node_mask.device)
    pairs = node_mask[:, :, None] & node_mask[:, None, :] & ~eye  # (B, target, source)
    b, target, source = pairs.nonzero(as_tuple=True)
    return torch.stack([b * E + source, b * E + target])


def _step_major_rows(b: torch.Tensor, j: torch.Tensor, steps: int, E: int) -> torch.Tensor:
    """(steps·R,) flat indices ``(b·steps + t)·E + j`` into (B·steps·E) rows of the nodes
    ``b·E + j`` (R,) at every step t, step-major: step 0's R rows, then step 1's, ..."""
    t = torch.arange(steps, device=b.device)[:, None]
    return (((b * steps)[None] + t) * E + j[None]).reshape(-1)


def edge_messages(v: torch.Tensor, node_mask: torch.Tensor, written_backward: bool = True) -> torch.Tensor:
    """Dense EdgeConv with identity edge function and max aggregation on complete graphs.

    Args:
        v (Tensor): node encodings, (..., E, C).
        node_mask (Tensor): (..., E) bool, broadcastable against ``v``'s leading shape.
        written_backward (bool): where a gradient is needed, use the backward pass written out for
            this function (:class:`_EdgeMessages`), which keeps two indices per channel for it,
            instead of autograd's pass through the masking, the two maxima and the concatenation
            (the reference it is tested against). The outputs are the same bit for bit. Default True.

    Returns:
        Tensor: ``[v_j, max_{j' ≠ j} v_j' − v_j]`` per node, (..., E, 2C); zeros on padded nodes and
        on nodes without neighbours, as PyG's empty max aggregation gives.
    """
    if written_backward and v.requires_grad and torch.is_grad_enabled() and not torch.compiler.is_compiling():
        return _EdgeMessages.apply(v, node_mask)[0]
    return _edge_messages(v, node_mask)[0]


def _edge_messages(v: torch.Tensor, node_mask: torch.Tensor):
    """The messages (..., E, 2C), the nodes of the largest and second-largest value per channel
    (..., 1, C) and the nodes that receive a message (..., E, 1)."""
    mask = node_mask.unsqueeze(-1)  # (..., E, 1)
    neg = torch.finfo(v.dtype).min
    masked = torch.where(mask, v, neg)
    top1, arg1 = masked.max(dim=-2, keepdim=True)  # (..., 1, C)
    top2, arg2 = masked.scatter(-2, arg1, neg).max(dim=-2, keepdim=True)  # the second largest
    nodes = torch.arange(v.shape[-2], device=v.device).view(-1, 1)  # (E, 1)
    others = torch.where(nodes == arg1, top2, top1)  # (..., E, C): max over j' != j
    has_neighbour = mask & (node_mask.sum(-1, keepdim=True) >= 2).unsqueeze(-1)
    # zeroed in place: as where(has_neighbour, ·, 0) bit for bit, without a second (..., E, 2C) tensor
    messages = torch.cat([v, others - v], dim=-1).masked_fill_(~has_neighbour, 0.0)
    return messages, arg1, arg2, has_neighbour


class _EdgeMessages(torch.autograd.Function):
    r""":func:`edge_messages` with its backward pass written out. With ``g = [g^v, g^o]`` the
    gradient of the messages (zero where a node receives none) and a₁, a₂ the nodes of the largest
    and second-largest value of a channel (at most one node each, as ``max`` picks them),

    .. math::
        \partial v_j = g^v_j - g^o_j + [j = a_1] \sum_{j' \ne a_1} g^o_{j'} + [j = a_2]\, g^o_{a_1}

    since every node but a₁ reads its "others" maximum from a₁, and a₁ reads it from a₂. Only a₁,
    a₂ (..., 1, C; one byte each where E ≤ 256) and the receiving nodes (..., E, 1) are kept for it.
    """

    generate_vmap_rule = True  # forward and backward are plain tensor code: torch.func may transform them

    @staticmethod
    def forward(v: torch.Tensor, node_mask: torch.Tensor):
        return _edge_messages(v, node_mask)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:  # separate from forward, as torch.func needs
        _, arg1, arg2, has_neighbour = output
        ctx.mark_non_differentiable(arg1, arg2, has_neighbour)
        # node numbers below 256 kept in one byte each instead of eight
        small = inputs[0].shape[-2] <= 256
        ctx.save_for_backward(*((arg1.to(torch.uint8), arg2.to(torch.uint8)) if small else (arg1, arg2)),
                              has_neighbour)
        ctx.shape = inputs[0].shape

    @staticmethod
    def backward(ctx, grad: torch.Tensor, *_):  # no gradient flows through the indices and the mask
        arg1, arg2, has_neighbour = ctx.saved_tensors
        arg1, arg2 = arg1.long(), arg2.long()
        C = grad.shape[-1] // 2  # each half masked on its own: no second (..., E, 2C) tensor
        g_own, g_others = (torch.where(has_neighbour, half, 0.0) for half in (grad[..., :C], grad[..., C:]))
        at_top = g_others.gather(-2, arg1)  # what a₁ itself read from a₂
        from_top = g_others.sum(-2, keepdim=True) - at_top  # what the other nodes read from a₁
        dv = (g_own - g_others).scatter_add(-2, arg1, from_top).scatter_add(-2, arg2, at_top)
        return dv.sum_to_size(ctx.shape), None  # over the leading dimensions node_mask broadcast


def _transformed(t: torch.Tensor) -> bool:
    """Whether ``t`` is seen through a ``torch.func`` transform (grad, vmap, ...), which the written
    GRU backward passes do not support: there the GRU is ``nn.GRU``."""
    wrapped = getattr(getattr(torch._C, "_functorch", None), "is_functorch_wrapped_tensor", None)
    return bool(wrapped(t)) if wrapped is not None else False


class GraphGRU(nn.Module):
    r"""EdgeConv (max) over the complete entity graph followed by a GRU (eqs. 1, 9).

    Args:
        in_channels (int): C, width of the node encodings v_j.
        hidden_channels (int): H, width of g_j.
        message (str): ``"dense"`` (default, fast) or ``"pyg"`` (PyG ``EdgeConv`` reference).
        learn_init (bool): initial state g^{-T1-1} = Linear(messages of the first step), as in the
            authors' code; False starts from zeros. Default True.
        pack_nodes (bool): :meth:`encode` runs the GRU over the real nodes only (padded slots
            output zeros either way, so this saves their time and memory) at the price of one
            device synchronisation per call (counting them); False runs every slot, the plain path
            it is tested against. Default True.
        lean (bool): while training with gradients on a CPU, :meth:`encode` runs the GRU with its
            backward pass written out (:func:`~omm_pem.gru_recompute.gru_sequence`,
            ``keep="gates"``), which keeps the r, z and n gates, (R, 3H) per step, and takes the
            n third of the recurrent product again in the backward pass, instead of the seven
            (R, H) tensors of ``nn.GRU``'s recorded steps: less of the GRU's memory at about the
            same speed. Outputs and gradients equal to rounding (tested). False runs
            ``nn.GRU``, the plain path; on CUDA ``nn.GRU`` (cuDNN's fused GRU) runs either way.
            Under a ``torch.func`` transform (per-sample gradients, say) ``nn.GRU`` runs.
            Default True.
        recompute (bool): while training with gradients, :meth:`encode` keeps only the GRU's
            input sequence, initial state and outputs for the backward pass and recomputes each
            step's gates there (:func:`~omm_pem.gru_recompute.gru_sequence`, ``keep="outputs"``)
            instead of holding them from the forward to the backward pass: about a quarter of the
            memory of ``nn.GRU`` for two more products with the weights. The outputs are bit for
            bit those of ``nn.GRU``, the gradients equal to rounding (tested). Default False.

    Shape:
        - v: (B, T, E, C) for :meth:`encode`, (B, E, C) for :meth:`step`
        - node_mask: (B, E) bool
        - outputs: (B, T, E, H) and the last state (B, E, H); zeros on padded nodes

    Example:
        >>> gru = GraphGRU(8, 16)
        >>> out, h = gru.encode(torch.randn(2, 5, 4, 8), torch.ones(2, 4, dtype=torch.bool))
        >>> out.shape, h.shape
        (torch.Size([2, 5, 4, 16]), torch.Size([2, 4, 16]))
    """

    def __init__(
        self,
        in_channels: int,
        hidden_channels: int,
        message: str = "dense",
        learn_init: bool = True,
        pack_nodes: bool = True,
        recompute: bool = False,
        lean: bool = True,
    ) -> None:
        super().__init__()
        if message not in ("dense", "pyg"):
            raise ValueError(f"message: expected 'dense' or 'pyg', got {message!r}")
        self.in_channels, self.hidden_channels, self.message = in_channels, hidden_channels, message
        self.pack_nodes, self.recompute, self.lean = pack_nodes, recompute, lean
        self.gru = nn.GRU(2 * in_channels, hidden_channels, batch_first=True)
        self.init = nn.Linear(2 * in_channels, hidden_channels) if learn_init else None
        self._conv = None

    def reset_parameters(self) -> None:
        """Re-initialise the GRU and the initial-state layer."""
        self.gru.reset_parameters()
        if self.init is not None:
            self.init.reset_parameters()

    def messages(self, v: torch.Tensor, node_mask: torch.Tensor) -> torch.Tensor:
        """Max-aggregated EdgeConv messages for one or many steps, (..., E, 2C)."""
        if self.message == "dense":
            return edge_messages(v, node_mask.view(node_mask.shape[0], *([1] * (v.dim() - 3)), -1))
        return self._pyg_messages(v, node_mask)

    def _pyg_messages(self, v: torch.Tensor, node_mask: torch.Tensor) -> torch.Tensor:
        from torch_geometric.nn import EdgeConv

        if self._conv is None:
            self._conv = EdgeConv(nn.Identity(), aggr="max")
        lead, (E, C) = v.shape[:-2], v.shape[-2:]
        mask = node_mask.view(node_mask.shape[0], *([1] * (v.dim() - 3)), E).expand(*lead, E)
        flat_mask = mask.reshape(-1, E)  # (G, E), one graph per sample and step
        edge_index = complete_graph_edge_index(flat_mask)
        out = self._conv(v.reshape(-1, C), edge_index).view(*lead, E, 2 * C)
        return torch.where(mask.unsqueeze(-1), out, 0.0)

    def initial_state(self, first_messages: torch.Tensor) -> torch.Tensor:
        """g before the first step, (..., H), from the first step's messages (..., 2C): (B, E, 2C),
        or the real nodes' rows (R, 2C) alone."""
        if self.init is None:
            return first_messages.new_zeros(*first_messages.shape[:-1], self.hidden_channels)
        return self.init(first_messages)

    def encode(
        self,
        v: torch.Tensor,
        node_mask: torch.Tensor,
        h: torch.Tensor | None = None,
        outputs_from: int = 0,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Run a whole window: one message-passing call for all T steps, one GRU call.

        Args:
            v (Tensor): (B, T, E, C).
            node_mask (Tensor): (B, E) bool.
            h (Tensor | None): state to continue from, (B, E, H); None uses :meth:`initial_state`.
            outputs_from (int): return g for the steps ``outputs_from``…T−1 only (the steps a
                caller decodes; the earlier ones are never put back into every slot). Default 0.

        Returns:
            tuple[Tensor, Tensor]: g for the steps asked for (B, T − outputs_from, E, H) and the
            last state (B, E, H).
        """
        self._check(v, node_mask, 4)
        B, T, E, _ = v.shape
        if not 0 <= outputs_from < T:
            raise ValueError(f"outputs_from: expected a step in [0, {T}), got {outputs_from!r}")
        m = self.messages(v, node_mask)  # (B, T, E, 2C)
        rows = self.packed_rows(node_mask)
        if rows is not None:  # the real nodes' sequences only
            # one gather takes the real rows step-major, as the GRU reads them, from m's own
            # layout, and one scatter puts the outputs back in (B, T, E) order (no transposed copies)
            b, j = rows.div(E, rounding_mode="floor"), rows.remainder(E)  # the real nodes b·E + j
            seq = m.reshape(B * T * E, -1).index_select(0, _step_major_rows(b, j, T, E)).view(T, rows.shape[0], -1)
            # the initial state of the real rows from their own first messages (a row-wise Linear)
            h0 = self.initial_state(seq[0]) if h is None else h.reshape(B * E, -1).index_select(0, rows)
            out_r, last_r = self._sequence(seq.transpose(0, 1), h0.unsqueeze(0))
            H, S = self.hidden_channels, T - outputs_from
            # index_put_ keeps only the indices for backward (index_copy would keep out_r and last_r)
            kept = out_r.transpose(0, 1)[outputs_from:].reshape(-1, H)  # (S·R, H), step-major
            out = out_r.new_zeros(B * S * E, H).index_put_((_step_major_rows(b, j, S, E),), kept)
            last = last_r.new_zeros(B * E, H).index_put_((rows,), last_r[0])
            return out.view(B, S, E, H), last.view(B, E, H)
        if h is None:
            h = self.initial_state(m[:, 0])
        seq = m.transpose(1, 2).reshape(B * E, T, -1)  # (B·E, T, 2C)
        out, last = self._sequence(seq, h.reshape(1, B * E, -1))
        keep = node_mask[:, None, :, None]
        out = torch.where(keep, out.view(B, E, T, -1).transpose(1, 2)[:, outputs_from:], 0.0)  # (B, S, E, H)
        return out, torch.where(node_mask[..., None], last.view(B, E, -1), 0.0)

    def _sequence(self, seq: torch.Tensor, h0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The GRU over (rows, T, 2C) sequences; in training, its backward pass written out where
        ``recompute`` (gates recomputed) or ``lean`` (on a CPU: gates kept) asks for it."""
        if self.training and torch.is_grad_enabled() and seq.shape[1] > 0 and not _transformed(seq):
            if self.recompute:
                return gru_sequence(self.gru, seq, h0, keep="outputs")
            if self.lean and seq.device.type == "cpu":
                return gru_sequence(self.gru, seq, h0, keep="gates")
        return self.gru(seq, h0)

    def step(
        self,
        v: torch.Tensor,
        node_mask: torch.Tensor,
        h: torch.Tensor,
        rows: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Advance one step: (B, E, C) encodings and state (B, E, H) -> new state (B, E, H).

        Args:
            rows (Tensor | None): :meth:`real_rows` of ``node_mask``, found once before a rollout:
                the GRU then runs on the real nodes only (padded slots output zeros either way),
                without a device synchronisation per step. None runs every slot.
        """
        self._check(v, node_mask, 3)
        B, E, _ = v.shape
        m = self.messages(v, node_mask).reshape(B * E, -1)  # (B·E, 2C)
        state = h.reshape(B * E, -1)
        g = self.gru  # one step of the same GRU, as a cell: no sequence set-up per call
        weights = (g.weight_ih_l0, g.weight_hh_l0, g.bias_ih_l0, g.bias_hh_l0)
        if rows is None:
            last = torch.gru_cell(m, state, *weights)
            return torch.where(node_mask[..., None], last.view(B, E, -1), 0.0)
        last = torch.gru_cell(m.index_select(0, rows), state.index_select(0, rows), *weights)
        return state.new_zeros(B * E, self.hidden_channels).index_copy_(0, rows, last).view(B, E, -1)

    def packed_rows(self, node_mask: torch.Tensor) -> torch.Tensor | None:
        """:meth:`real_rows` where the GRU packs the real nodes (``pack_nodes``), else None. Inside
        a compiled graph always None: the rows' number depends on the data, and the graph keeps
        static shapes by running every slot."""
        return self.real_rows(node_mask) if self.pack_nodes and not torch.compiler.is_compiling() else None

    @staticmethod
    def real_rows(node_mask: torch.Tensor) -> torch.Tensor:
        """(R,) long: the flat indices ``b · E + j`` of the real nodes, for :meth:`step`'s ``rows``."""
        check_bool_mask("node_mask", node_mask, 2, "(B, E)")
        return node_mask.reshape(-1).nonzero().squeeze(1)

    def _check(self, v: torch.Tensor, node_mask: torch.Tensor, ndim: int) -> None:
        layout = "(B, T, E, C)" if ndim == 4 else "(B, E, C)"
        check_dims("v", v, ndim, layout, last=self.in_channels)
        check_bool_mask("node_mask", node_mask, 2, "(B, E)")
        if node_mask.shape != (v.shape[0], v.shape[-2]):
            raise ValueError(
                f"node_mask: expected shape ({v.shape[0]}, {v.shape[-2]}) matching v, got "
                f"{tuple(node_mask.shape)}"
            )

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.hidden_channels}, message={self.message!r}"
