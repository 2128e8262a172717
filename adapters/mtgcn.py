r"""MTGCN: a multi-task graph convolutional network that repairs and forecasts (one-shot).

Cui & Sun, "Towards Accurate 3D Human Motion Prediction from Incomplete Observations", CVPR 2021,
built on the GCN of LTD (Mao et al., "Learning Trajectory Dependencies for Human Motion
Prediction", ICCV 2019); reimplemented from ``backbones.md`` §4 (no official code exists).

Every coordinate is a graph node (LTD style): the J·D body coordinates, the 2·F_h finger angles
and the N·K·D object coordinates (KIT MoCap: n = 293). A node carries the DCT of its trajectory
over the T1 + T2 frames (the observation padded by repeating its last frame), its object's class
one-hot ("we modify [MTGCN] to include the object label and pose", the seed paper) and a missing
flag (the masked arm). Graph convolutions with a learnable dense adjacency,

.. math::
    \mathrm{GC}(X) = A\,X\,W + b,

form a shared trunk (GC, BatchNorm, tanh, dropout, then residual GC blocks) and two branches that
share it: **repair** (the observed frames, absolute) and **prediction** (the future frames). Each
branch is a GC block and a GC to the DCT coefficients, added to the input's (a residual in DCT
space), then the inverse DCT. The prediction branch's frames T1−1 … T1+T2−1 are turned into
per-step displacements Δ^t, the "velocities" the seed paper forecasts; without modules the
forecast is the last reconstructed frame plus Σ Δ.

Choices where the sources are silent (``backbones.md`` §8, marked *choice* below): coordinate
nodes rather than marker nodes; padded object slots zeroed (they send nothing through A); the
trunk has 2 blocks and each branch 1 (≈ 2.85 M parameters at KIT MoCap sizes). *Choice*: the
repair branch reads the unimanual input and the prediction branch reads a complete past, the
model's reconstruction (0:2, and in training) or the true one (0:2*), both through the one shared
trunk. ``backbones.md`` §4.4 proposes one trunk pass over the unimanual input for both branches;
then 0:2* feeds the prediction branch an input it never saw in training (complete arm, no missing
flags), and on the synthetic benchmark its gates and forecasts degraded there (0:2* overall
38.0 mm with modules against 25.0 mm without), so each branch reads the input of its stage, as
the seed model's stages do. Features for the OMM and the PEM: each branch's hidden node features
averaged over an entity's nodes, with the entity's output and its displacement at frame t,
through one Linear per entity type.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import nn

from omm_pem.data.batch import Batch
from omm_pem.model.config import ForecasterConfig

from .base import BackboneOutput

__all__ = ["MTGCN", "GraphConv", "GCBlock", "dct_matrix"]


def dct_matrix(n: int) -> torch.Tensor:
    """Orthonormal DCT-II matrix D (n, n): D[k, i] = w_k cos(π (i + ½) k / n); D⁻¹ = Dᵀ."""
    i = torch.arange(n, dtype=torch.float64)
    k = i[:, None]
    d = torch.cos(math.pi * (i[None] + 0.5) * k / n) * math.sqrt(2.0 / n)
    d[0] = math.sqrt(1.0 / n)
    return d.float()


class GraphConv(nn.Module):
    """LTD's graph convolution A·(X W) + b with a learnable dense adjacency A (n × n).

    Shape:
        x: (B, n, F_in) -> (B, n, F_out)
    """

    def __init__(self, in_features: int, out_features: int, nodes: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(in_features, out_features))
        self.adjacency = nn.Parameter(torch.empty(nodes, nodes))
        self.bias = nn.Parameter(torch.empty(out_features))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Uniform in ±1/√F_out, as LTD."""
        bound = 1.0 / math.sqrt(self.weight.shape[1])
        for p in (self.weight, self.adjacency, self.bias):
            nn.init.uniform_(p, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.adjacency @ (x @ self.weight) + self.bias


class GCBlock(nn.Module):
    """Residual block: twice [GC, BatchNorm over the n·F features, tanh, dropout], plus the input.

    ``node_mask`` (B, n) zeroes padded nodes after every layer, so they send nothing through A.
    """

    def __init__(self, features: int, nodes: int, dropout: float) -> None:
        super().__init__()
        self.convs = nn.ModuleList(GraphConv(features, features, nodes) for _ in range(2))
        self.norms = nn.ModuleList(nn.BatchNorm1d(nodes * features) for _ in range(2))
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, node_mask: torch.Tensor) -> torch.Tensor:
        y = x
        for conv, norm in zip(self.convs, self.norms, strict=True):
            y = _layer(conv, norm, self.dropout, y, node_mask)
        return y + x


def _layer(conv: GraphConv, norm: nn.BatchNorm1d, dropout: nn.Module, x, node_mask) -> torch.Tensor:
    y = norm(conv(x).flatten(1)).view(x.shape[0], x.shape[1], -1)
    return dropout(torch.tanh(y)) * node_mask[..., None]


class MTGCN(nn.Module):
    """The MTGCN backbone (one-shot); see the module docstring.

    Args:
        config (ForecasterConfig): data sizes; the width is ``hidden`` (H = 256 by default).
        features (bool): expose per-entity features for the OMM and the PEM (adds two Linear
            maps per branch). Default False.
        trunk_blocks (int): GC blocks in the shared trunk (*choice*). Default 2.
        dropout (float): LTD's dropout. Default 0.5.

    Shape:
        see :class:`~omm_pem.adapters.Backbone`; features are (B, T, N+1, H).
    """

    autoregressive = False

    def __init__(self, config: ForecasterConfig, features: bool = False, trunk_blocks: int = 2,
                 dropout: float = 0.5) -> None:  # fmt: skip
        super().__init__()
        c = self.config = config
        H, T = c.hidden, c.observed + c.future
        self.obj_coords, self.human_coords = c.markers * c.dims, c.num_joints * c.dims + 2 * c.fingers
        n = c.num_objects * self.obj_coords + self.human_coords  # objects first, human last
        self.nodes, self.feature_dim = n, H
        self.register_buffer("dct", dct_matrix(T), persistent=False)
        self.register_buffer("human_label", torch.zeros(c.num_classes), persistent=False)
        self.input = GraphConv(T + c.num_classes + 1, H, n)
        self.input_norm = nn.BatchNorm1d(n * H)
        self.dropout = nn.Dropout(dropout)
        self.trunk = nn.ModuleList(GCBlock(H, n, dropout) for _ in range(trunk_blocks))
        self.branch_blocks = nn.ModuleList(GCBlock(H, n, dropout) for _ in range(2))  # repair, prediction
        self.branch_out = nn.ModuleList(GraphConv(H, T, n) for _ in range(2))
        self.features = None
        if features:  # per branch: objects, human
            self.features = nn.ModuleList(
                nn.Linear(H + 2 * width, H) for _ in range(2) for width in (self.obj_coords, self.human_coords)
            )
        missing = torch.zeros(2, n)  # missing flag of each node when side 0 / 1 is masked
        for side, arm in enumerate(c.arm_index):
            joints = torch.tensor(arm)
            base = c.num_objects * self.obj_coords
            coords = (base + joints[:, None] * c.dims + torch.arange(c.dims)).reshape(-1)
            missing[side, coords] = 1.0
            if c.fingers:
                start = base + c.num_joints * c.dims + side * c.fingers
                missing[side, start : start + c.fingers] = 1.0
        self.register_buffer("missing", missing, persistent=False)

    # -- protocol ---------------------------------------------------------------------------
    def reconstruct(self, batch: Batch) -> BackboneOutput:
        """The repair branch on the unimanual input (missing flags on the masked arm)."""
        flags = self.missing[batch.side]  # (B, n)
        obs = (batch.observed_human, batch.observed_fingers, batch.observed_objects)
        return self._branch(0, batch, *obs, flags)

    def start(self, batch: Batch, human, fingers, objects, memory: Any = None) -> tuple[BackboneOutput, None]:
        """All T2 displacements: the prediction branch on a complete past (B, T1, ...), flags 0."""
        flags = human.new_zeros(human.shape[0], self.nodes)
        return self._branch(1, batch, human, fingers, objects, flags), None

    # -- network ----------------------------------------------------------------------------
    def _branch(self, k: int, batch: Batch, human, fingers, objects, flags) -> BackboneOutput:
        """The shared trunk, then branch ``k`` (0 repair, 1 prediction), then the inverse DCT."""
        c = self.config
        B, T1, T = human.shape[0], c.observed, c.observed + c.future
        node_mask = self._node_mask(batch.object_mask).to(human.dtype)  # (B, n)
        seq = self._nodes(human, fingers, objects)  # (B, T1, n)
        padded = torch.cat([seq, seq[:, -1:].expand(B, T - T1, -1)], dim=1)  # (B, T, n)
        dct = self.dct.to(human.dtype)
        coeffs = torch.einsum("kt,btn->bnk", dct, padded)  # (B, n, T)
        labels = torch.cat([batch.object_labels.repeat_interleave(self.obj_coords, 1),
                            self.human_label.expand(B, self.human_coords, -1)], 1)  # (B, n, C)  # fmt: skip
        x = torch.cat([coeffs, labels, flags[..., None]], -1) * node_mask[..., None]
        h = _layer(self.input, self.input_norm, self.dropout, x, node_mask)
        for block in self.trunk:
            h = block(h, node_mask)
        hidden = self.branch_blocks[k](h, node_mask)  # (B, n, H)
        dct_out = (self.branch_out[k](hidden) + coeffs) * node_mask[..., None]  # residual in DCT space
        traj = torch.einsum("kt,bnk->btn", dct, dct_out)  # (B, T, n), the inverse DCT
        if k == 0:  # repair: positions of the observed frames, and their frame-to-frame steps
            positions = traj[:, :T1]
            steps = positions - torch.cat([positions[:, :1], positions[:, :-1]], 1)
            return self._read(k, positions, positions, steps, hidden, batch.object_mask)
        positions = traj[:, T1:]  # prediction: Δ^t = P^{T1-1+t} - P^{T1-2+t}, t = 1 … T2
        steps = positions - traj[:, T1 - 1 : -1]
        return self._read(k, steps, positions, steps, hidden, batch.object_mask)

    def _read(self, k, values, positions, steps, hidden, object_mask) -> BackboneOutput:
        """Branch ``k``'s node values (B, T', n) as poses or displacements, with the features."""
        c = self.config
        B, T, N, No = values.shape[0], values.shape[1], c.num_objects, c.num_objects * self.obj_coords
        JD = c.num_joints * c.dims
        objects = values[..., :No].unflatten(-1, (N, c.markers, c.dims))
        human = values[..., No : No + JD].unflatten(-1, (c.num_joints, c.dims))
        fingers = values[..., No + JD :].unflatten(-1, (2, c.fingers)) if c.fingers else None
        g = None
        if self.features is not None:
            pooled_obj = hidden[:, :No].unflatten(1, (N, self.obj_coords)).mean(2)  # (B, N, H)
            pooled_h = hidden[:, No:].mean(1)  # (B, H)
            obj_in = torch.cat([pooled_obj[:, None].expand(B, T, N, -1), positions[..., :No].unflatten(-1, (N, -1)),
                                steps[..., :No].unflatten(-1, (N, -1))], -1)  # (B, T, N, H + 2KD)  # fmt: skip
            h_in = torch.cat([pooled_h[:, None].expand(B, T, -1), positions[..., No:], steps[..., No:]], -1)
            g_obj = self.features[2 * k](obj_in) * object_mask[:, None, :, None]
            g = torch.cat([g_obj, self.features[2 * k + 1](h_in)[:, :, None]], 2)  # (B, T, N+1, H)
        return BackboneOutput(objects=objects, human=human, fingers=fingers, features=g)

    def _nodes(self, human, fingers, objects) -> torch.Tensor:
        """(B, T, J, D), (B, T, 2, F_h) | None, (B, T, N, K, D) -> coordinate nodes (B, T, n)."""
        parts = [objects.flatten(2), human.flatten(2)]
        if fingers is not None:
            parts.append(fingers.flatten(2))
        return torch.cat(parts, -1)

    def _node_mask(self, object_mask: torch.Tensor) -> torch.Tensor:
        B = object_mask.shape[0]
        obj = object_mask.repeat_interleave(self.obj_coords, 1)
        return torch.cat([obj, obj.new_ones(B, self.human_coords)], 1)

