r"""CAHMP: context-aware human motion prediction with a semantic graph and a residual GRU (autoregressive).

Corona, Pumarola, Alenyà & Moreno-Noguer, "Context-aware Human Motion Prediction", CVPR 2020;
reimplemented from ``backbones.md`` §5 (no official code exists; the human branch follows
Martinez et al.'s residual GRU as ported in ``enriccorona/human-motion-prediction-pytorch``).

The human and the objects are nodes of a semantic graph. At every step t:

.. math::
    f_j^t = \mathrm{Emb}([x_j^t, l_j])\ \text{or}\ \mathrm{Emb}([y^t, \text{fingers}^t]),\qquad
    c_i^t = \sum_j \mathrm{softmax}_j\big(\mathrm{LeakyReLU}(a^\top [W f_i^t \,\|\, W f_j^t])\big)\, W f_j^t

    h_{\mathrm{ctx},j}^t = \mathrm{GRU}_{\mathrm{ctx}}([f_j^t, c_j^t];\ h_{\mathrm{ctx},j}^{t-1}),\qquad
    h_{\mathrm{mot}}^t = \mathrm{GRU}_{\mathrm{mot}}([y^t, \text{fingers}^t];\ h_{\mathrm{mot}}^{t-1})

    \hat{y}^{t+1} = y^t + W_h [h_{\mathrm{mot}}^t ; h_{\mathrm{ctx},h}^t],\qquad
    \hat{x}_i^{t+1} = x_i^t + W_o [h_{\mathrm{ctx},i}^t ; l_i]

The context GRU's weights are shared over the nodes; attention spans the real entities (self
included), padded slots masked. Interactions are updated at every step (the paper's "update"
variant). One set of recurrent weights encodes both the unimanual window (reconstruction heads,
absolute poses, trained to recover the missing arm and the objects as the seed paper did) and the
bimanual past before the rollout (residual heads), as Martinez's "tied" encoder–decoder.
Sizes: E = C = ``hidden``, M = 11/4 · ``hidden`` (704, ≈ 3.0 M parameters at KIT MoCap sizes).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn
from torch.nn import functional as F

from omm_pem.data.batch import Batch
from omm_pem.model.config import ForecasterConfig

from .base import BackboneOutput

__all__ = ["CAHMP", "GraphAttention"]


class GraphAttention(nn.Module):
    """Single-head graph attention (GAT form) over the complete graph of real nodes, self included.

    Args:
        in_features (int): width of the node inputs.
        out_features (int): width of W f and of the context.
        negative_slope (float): LeakyReLU slope of the score. Default 0.2.

    Shape:
        f: (..., E, F_in); node_mask: (..., E) bool, broadcastable; output (..., E, F_out), zeros on
        padded nodes.
    """

    def __init__(self, in_features: int, out_features: int, negative_slope: float = 0.2) -> None:
        super().__init__()
        self.proj = nn.Linear(in_features, out_features, bias=False)
        self.att_target = nn.Linear(out_features, 1, bias=False)
        self.att_source = nn.Linear(out_features, 1)
        self.negative_slope = negative_slope

    def forward(self, f: torch.Tensor, node_mask: torch.Tensor) -> torch.Tensor:
        wf = self.proj(f)  # (..., E, C)
        score = self.att_target(wf) + self.att_source(wf).transpose(-1, -2)  # (..., E_i, E_j)
        score = F.leaky_relu(score, self.negative_slope).masked_fill(~node_mask[..., None, :], float("-inf"))
        context = torch.softmax(score, dim=-1) @ wf
        return context * node_mask[..., None]


class CAHMP(nn.Module):
    """The CAHMP backbone (autoregressive); see the module docstring.

    Args:
        config (ForecasterConfig): data sizes; widths from ``hidden``.
        features (bool): expose features for the OMM and the PEM: h_ctx for the objects and a
            Linear of [h_mot; h_ctx,h] to C for the human. Default False.
        motion_hidden (int | None): M; default 11/4 · ``hidden``.

    Shape:
        see :class:`~omm_pem.adapters.Backbone`; features are (B, [T,] N+1, C).
    """

    autoregressive = True
    teacher_forcing = 0.6  # the seed model's ratio (backbones.md §5.4)

    def __init__(self, config: ForecasterConfig, features: bool = False, motion_hidden: int | None = None) -> None:
        super().__init__()
        c = self.config = config
        E = C = c.hidden
        M = motion_hidden or round(c.hidden * 11 / 4)
        pose = c.num_joints * c.dims + 2 * c.fingers
        self.feature_dim = C
        self.embed_objects = nn.Linear(c.markers * c.dims + c.num_classes, E)
        self.embed_human = nn.Linear(pose, E)
        self.attention = GraphAttention(E, C)
        self.context = nn.GRU(E + C, C, batch_first=True)  # shared over nodes
        self.motion = nn.GRU(pose, M, batch_first=True)  # Martinez's residual GRU
        self.heads = nn.ModuleDict({
            stage: nn.ModuleDict({"human": nn.Linear(M + C, pose),
                                  "objects": nn.Linear(C + c.num_classes, c.markers * c.dims)})
            for stage in ("reconstruction", "forecast")
        })  # fmt: skip
        self.human_features = nn.Linear(M + C, C) if features else None

    # -- protocol ---------------------------------------------------------------------------
    def reconstruct(self, batch: Batch) -> BackboneOutput:
        """Encode the unimanual window; absolute reconstruction heads at every step."""
        ctx, mot, _ = self._run(batch, batch.observed_human, batch.observed_fingers, batch.observed_objects)
        return self._read(ctx, mot, batch, "reconstruction")

    def start(self, batch: Batch, human, fingers, objects, memory: Any = None) -> tuple[BackboneOutput, Any]:
        """Encode the bimanual past (B, T1, ...); the residual heads give the first displacement."""
        ctx, mot, state = self._run(batch, human, fingers, objects)
        return self._read(ctx[:, -1], mot[:, -1], batch, "forecast"), (batch, state)

    def step(self, state: Any, human, fingers, objects) -> tuple[BackboneOutput, Any]:
        """Feed one frame (B, J, D), (B, 2, F_h) | None, (B, N, K, D); next displacement."""
        batch, hidden = state
        ctx, mot, hidden = self._run(batch, human[:, None], None if fingers is None else fingers[:, None],
                                     objects[:, None], hidden)  # fmt: skip
        return self._read(ctx[:, 0], mot[:, 0], batch, "forecast"), (batch, hidden)

    # -- network ----------------------------------------------------------------------------
    def _run(self, batch: Batch, human, fingers, objects, hidden=None):
        """Frames (B, T, ...) -> context states (B, T, N+1, C), motion states (B, T, M), last states."""
        B, T, N = objects.shape[:3]
        labels = batch.object_labels[:, None].expand(B, T, N, -1)
        pose = human.flatten(2) if fingers is None else torch.cat([human.flatten(2), fingers.flatten(2)], -1)
        f = torch.cat([self.embed_objects(torch.cat([objects.flatten(3), labels], -1)),
                       self.embed_human(pose)[:, :, None]], 2)  # (B, T, N+1, E)  # fmt: skip
        node_mask = torch.cat([batch.object_mask, batch.object_mask.new_ones(B, 1)], 1)  # (B, N+1)
        keep = node_mask[:, None, :, None]
        x = torch.cat([f, self.attention(f, node_mask[:, None])], -1) * keep  # (B, T, N+1, E+C)
        h_ctx, h_mot = (None, None) if hidden is None else hidden
        ctx, h_ctx = self.context(x.transpose(1, 2).reshape(B * (N + 1), T, -1), h_ctx)
        ctx = ctx.view(B, N + 1, T, -1).transpose(1, 2) * keep  # (B, T, N+1, C)
        mot, h_mot = self.motion(pose, h_mot)  # (B, T, M)
        return ctx, mot, (h_ctx, h_mot)

    def _read(self, ctx, mot, batch: Batch, stage: str) -> BackboneOutput:
        """The heads of ``stage`` on states (B, [T,] N+1, C) and (B, [T,] M)."""
        c, heads = self.config, self.heads[stage]
        N = c.num_objects
        g_obj = ctx[..., :N, :]
        labels = batch.object_labels.view(ctx.shape[0], *([1] * (ctx.dim() - 3)), N, -1).expand(*g_obj.shape[:-1], -1)
        mask = batch.object_mask.view(ctx.shape[0], *([1] * (ctx.dim() - 3)), N, 1, 1)
        objects = heads["objects"](torch.cat([g_obj, labels], -1)).unflatten(-1, (c.markers, c.dims)) * mask
        g_h = torch.cat([mot, ctx[..., N, :]], -1)  # [h_mot; h_ctx,h]
        out = heads["human"](g_h)
        JD = c.num_joints * c.dims
        human = out[..., :JD].unflatten(-1, (c.num_joints, c.dims))
        fingers = out[..., JD:].unflatten(-1, (2, c.fingers)) if c.fingers else None
        g = None
        if self.human_features is not None:
            g = torch.cat([g_obj, self.human_features(g_h).unsqueeze(-2)], -2)  # (B, [T,] N+1, C)
        return BackboneOutput(objects=objects, human=human, fingers=fingers, features=g)
