r"""Mod: a graph GRU with a conditional VAE over wrist and object nodes, body and finger decoders.

Razali & Demiris, "Action-Conditioned Generation of Bimanual Object Manipulation Sequences",
AAAI 2023 (``HaziqRazali/Action-Conditioned-Generation-of-Bimanual-Object-Manipulation-Sequences``
@ ``dba3eef``, ``models/action2pose/graph_v1.py``), adapted for forecasting as the seed paper did
and as ``backbones.md`` §6.3 proposes. Facts and formulas come from there; the code is our own.

Nodes: the N object slots (K·D markers) and two wrist nodes (the hand markers of each side), each
embedded and concatenated with its one-hot (C classes + left + right). Per step:

.. math::
    (\mu_p, \log\sigma_p^2) = \mathrm{prior}(v^t),\qquad
    (\mu_q, \log\sigma_q^2) = \mathrm{posterior}(v^{\mathrm{target}}),\qquad
    z^t \sim \mathcal{N}(\mu, \sigma^2)\ \text{(posterior where fed true frames in training, else prior)}

    g^t = \mathrm{EdgeConv}_{\mathrm{out}}\big(\mathrm{GRU}([\mathrm{EdgeConv}(v^t), z^t, p^t])\big),\qquad
    \hat{x}^{t+1} = x^t + W_o [g_i^t, l_i],\quad \hat{w}^{t+1} = w^t + W_w [g_s^t, l_s]

where each EdgeConv is an MLP with max aggregation over the complete graph of real nodes and each
GRU has 2 layers whose initial state is a Linear of the first input. A body GRU maps the other
markers and the (detached) new wrist markers to the other markers' displacement; a finger GRU per
hand reads its previous angles and an attention-weighted hand–object edge feature and outputs
absolute angles. The KL term, KL(prior ‖ posterior) as released, reaches the optimiser through
``BackboneOutput.auxiliary_loss`` (weight ``kl_weight``).

Adaptation (``backbones.md`` §6.3): no action label (the finger attention's action query becomes a
learned query per hand); the progress ratio p^t is the frame index / (T1 + T2); absolute
reconstruction heads read the unimanual window (trained on the missing arm and the objects, as the
seed paper did); forecasting rolls out the velocity heads; evaluation averages 16 samples.
As released, z comes from the posterior for the windows fed true frames (teacher-forced ones, which
the rollout feeds bit for bit) and from the prior for the windows fed their own predictions, so the
decoder learns to work from the prior's z; the reconstruction pass, always fed the observation,
draws that choice per window with the same ratio. *Choices*: one set of recurrent weights encodes
the unimanual window and the bimanual past; each hand uses its own finger GRU (the release builds
both but runs the left one for both hands).
Sizes: GRU hidden h = 13/16 · ``hidden`` (208), edge and embedding width ``hidden``/4, z = 4 per
node: ≈ 3.0 M parameters at KIT MoCap sizes.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from omm_pem.data.batch import Batch
from omm_pem.model.config import ForecasterConfig

from .base import BackboneOutput

__all__ = ["Mod", "EdgeMLP", "GraphRecurrent"]


class EdgeMLP(nn.Module):
    """EdgeConv with an MLP edge function, ReLU after each layer, max over neighbours j ≠ i.

    The first layer on [x_i, x_j − x_i] is split as (W_a − W_b) x_i + W_b x_j, so it runs per node
    (DESIGN §7). Nodes without a real neighbour, and padded nodes, output zeros.

    Shape:
        x: (..., E, F_in); node_mask: (..., E) bool, broadcastable; output (..., E, width).
    """

    def __init__(self, in_features: int, width: int, layers: int = 2) -> None:
        super().__init__()
        self.centre = nn.Linear(in_features, width)
        self.neighbour = nn.Linear(in_features, width, bias=False)
        self.rest = nn.ModuleList(nn.Linear(width, width) for _ in range(layers - 1))

    def forward(self, x: torch.Tensor, node_mask: torch.Tensor) -> torch.Tensor:
        E = x.shape[-2]
        eye = torch.eye(E, dtype=torch.bool, device=x.device)
        valid = node_mask.unsqueeze(-2) & ~eye  # (..., E_i, E_j)
        keep = (valid.any(-1) & node_mask).unsqueeze(-1)
        centre, neighbour = self.centre(x), self.neighbour(x)
        if not self.rest:  # one layer: max_j relu(a_i + b_j) = relu(a_i + max_{j != i} b_j), O(E)
            out = torch.relu(centre + _max_over_others(neighbour, node_mask))
            return torch.where(keep, out, 0.0)
        h = torch.relu(centre.unsqueeze(-2) + neighbour.unsqueeze(-3))  # (..., E_i, E_j, W)
        for layer in self.rest:
            h = torch.relu(layer(h))
        out = h.masked_fill(~valid.unsqueeze(-1), float("-inf")).amax(-2)
        return torch.where(keep, out, 0.0)


def _max_over_others(b: torch.Tensor, node_mask: torch.Tensor) -> torch.Tensor:
    """max over real j != i of b_j, per node i (..., E, W), from the two largest values per channel."""
    masked = b.masked_fill(~node_mask.unsqueeze(-1), float("-inf"))
    top1, arg = masked.max(dim=-2, keepdim=True)
    top2 = masked.scatter(-2, arg, float("-inf")).amax(dim=-2, keepdim=True)
    nodes = torch.arange(b.shape[-2], device=b.device).view(-1, 1)
    return torch.where(nodes == arg, top2, top1)


class GraphRecurrent(nn.Module):
    """EdgeConv messages, extra inputs, and a multi-layer GRU per node (Mod's graph GRU).

    Shape:
        v: (B, T, E, F); node_mask: (B, E); extra: (B, T, E, X); output (B, T, E, H) and the state
        (layers, B·E, H).
    """

    def __init__(self, in_features: int, width: int, extra: int, hidden: int, layers: int = 2) -> None:
        super().__init__()
        self.edge = EdgeMLP(in_features, width)
        self.gru = nn.GRU(width + extra, hidden, layers, batch_first=True)
        self.init = nn.Linear(width + extra, layers * hidden)  # initial state from the first input
        self.layers, self.hidden = layers, hidden

    def forward(self, v, node_mask, extra, state=None):
        B, T, E = v.shape[:3]
        x = torch.cat([self.edge(v, node_mask[:, None]), extra], -1)
        seq = x.transpose(1, 2).reshape(B * E, T, -1)
        real = node_mask.reshape(-1).nonzero().squeeze(1)  # the GRU runs on real nodes only
        if state is None:
            state = seq.new_zeros(self.layers, B * E, self.hidden)
            first = _initial_state(self.init, seq[real, 0], self.layers)
        else:
            first = state[:, real]
        out, last = self.gru(seq[real], first.contiguous())
        out = seq.new_zeros(B * E, T, self.hidden).index_copy(0, real, out)
        return out.view(B, E, T, -1).transpose(1, 2), state.index_copy(1, real, last)


def _initial_state(init: nn.Linear, first: torch.Tensor, layers: int) -> torch.Tensor:
    """A GRU's initial state (layers, R, H) from its first input (R, F), in the GRU's range (−1, 1).

    *Choice*: the release uses the Linear alone; on centimetre inputs that starts the state near
    ±170 and, at short training budgets, the forecast drifted by centimetres per step.
    """
    return torch.tanh(init(first)).view(first.shape[0], layers, -1).transpose(0, 1).contiguous()


def _fed_truth(fed: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """(B,) bool: the windows fed the true frames (teacher forcing feeds them bit for bit)."""
    return (fed == truth).flatten(1).all(1)


class Mod(nn.Module):
    """The Mod backbone (autoregressive, stochastic); see the module docstring.

    Args:
        config (ForecasterConfig): data sizes; widths from ``hidden``.
        features (bool): expose features for the OMM and the PEM: g for the objects, a Linear of
            [mean of the wrist nodes' g, body GRU state] for the human. Default False.
        hand_index (Tensor | None): (2, H_n) hand joints per side; default the last min(5, A) arm
            joints (the KIT MMM hand markers HPS, HTS, IFD, WPS, WTS).
        kl_weight (float): weight of the KL term, the release's KL-to-pose ratio (1e-3) at the
            project's pose weight λ1 = 1e-2. Default 1e-5.

    Shape:
        see :class:`~omm_pem.adapters.Backbone`; features are (B, [T,] N+1, ``hidden``/4).
    """

    autoregressive = True
    teacher_forcing = 0.6  # the release's ratio (backbones.md §6.2)
    samples = 16  # "As Mod is a stochastic model, we average its output over 16 runs."

    def __init__(self, config: ForecasterConfig, features: bool = False, hand_index: torch.Tensor | None = None,
                 kl_weight: float = 1e-5) -> None:  # fmt: skip
        super().__init__()
        c = self.config = config
        arms = torch.tensor(c.arm_index)
        hands = arms[:, -min(5, arms.shape[1]) :] if hand_index is None else torch.as_tensor(hand_index)
        body = torch.tensor([j for j in range(c.num_joints) if j not in set(hands.flatten().tolist())])
        self.register_buffer("hand_index", hands, persistent=False)
        self.register_buffer("body_index", body, persistent=False)
        h, w, L, Z = round(c.hidden * 13 / 16), c.hidden // 4, c.num_classes + 2, 4
        self.hidden, self.width, self.latent, self.kl_weight = h, w, Z, kl_weight
        self.feature_dim = w
        hand_dims, obj_dims, D = hands.shape[1] * c.dims, c.markers * c.dims, c.dims
        self.encode_objects, self.encode_hands = nn.Linear(obj_dims, w), nn.Linear(hand_dims, w)
        self.prior = GraphRecurrent(w + L, w, 1, h)
        self.posterior = GraphRecurrent(w + L, w, 1, h)
        self.prior_head, self.posterior_head = nn.Linear(h, 2 * Z), nn.Linear(h, 2 * Z)
        self.decoder = GraphRecurrent(w + L, w, Z + 1, h)
        self.decoder_out = EdgeMLP(h, w, layers=1)
        self.heads = nn.ModuleDict({
            stage: nn.ModuleDict({"objects": nn.Linear(w + L, obj_dims), "hands": nn.Linear(w + L, hand_dims),
                                  "body": nn.Linear(h, len(body) * D)})
            for stage in ("reconstruction", "forecast")
        })  # fmt: skip
        self.body = nn.GRU(c.num_joints * D, h, 2, batch_first=True)
        self.body_init = nn.Linear(c.num_joints * D, 2 * h)
        self.fingers = None
        if c.fingers:
            q, fe, Fi = c.hidden // 2, c.hidden // 8, c.fingers + c.hidden // 8 + L
            self.fingers = nn.ModuleDict({
                "key": nn.Linear(L, q), "hand": nn.Linear(hand_dims, fe), "object": nn.Linear(obj_dims, fe),
                "gru": nn.ModuleList(nn.GRU(Fi, h, 2, batch_first=True) for _ in range(2)),
                "init": nn.ModuleList(nn.Linear(Fi, 2 * h) for _ in range(2)),
                "out": nn.ModuleList(nn.Linear(h, c.fingers) for _ in range(2)),
            })  # fmt: skip
            self.finger_query = nn.Parameter(torch.randn(2, q) / q**0.5)  # replaces the action query
        self.human_features = nn.Linear(w + h, w) if features else None

    # -- protocol ---------------------------------------------------------------------------
    def reconstruct(self, batch: Batch) -> BackboneOutput:
        """Encode the unimanual window; absolute heads reconstruct each observed frame."""
        fed = (batch.observed_human, batch.observed_fingers, batch.observed_objects)
        target, posterior = None, None
        if self.training:  # the release's per-window draw: posterior z for a share of the windows
            target = (batch.past("human"), batch.past("objects"))
            posterior = torch.rand(batch.batch_size, device=batch.human.device) < self.teacher_forcing
        out, _ = self._run(batch, *fed, target, None, 0, "reconstruction", posterior)
        return out

    def start(self, batch: Batch, human, fingers, objects, memory: Any = None) -> tuple[BackboneOutput, Any]:
        """Encode the bimanual past (B, T1, ...); the last step gives the first displacement."""
        target, posterior = None, None
        if self.training:  # the posterior sees each step's next frame
            target = tuple(torch.cat([x[:, 1:], batch.future(name)[:, :1]], 1)
                           for x, name in ((human, "human"), (objects, "objects")))  # fmt: skip
            posterior = _fed_truth(human, batch.past("human"))
        out, state = self._run(batch, human, fingers, objects, target, None, 0, "forecast", posterior)
        last = [None if v is None else v[:, -1] for v in (out.objects, out.human, out.fingers, out.features)]
        last = BackboneOutput(*last, auxiliary_loss=out.auxiliary_loss)
        return last, (batch, state, human.shape[1])

    def step(self, state: Any, human, fingers, objects) -> tuple[BackboneOutput, Any]:
        """Feed one frame (B, ...) at index ``t``; the displacement to frame t + 1."""
        batch, hidden, t = state
        k = t - batch.observed_steps + 1  # the future frame the posterior sees
        target, posterior = None, None
        if self.training:
            target = (batch.future("human")[:, k : k + 1], batch.future("objects")[:, k : k + 1])
            posterior = _fed_truth(human, batch.future("human")[:, k - 1])
        out, hidden = self._run(batch, human[:, None], None if fingers is None else fingers[:, None], objects[:, None],
                                target, hidden, t, "forecast", posterior)  # fmt: skip
        squeeze = [None if v is None else v[:, 0] for v in (out.objects, out.human, out.fingers, out.features)]
        return BackboneOutput(*squeeze, auxiliary_loss=out.auxiliary_loss), (batch, hidden, t + 1)

    # -- network ----------------------------------------------------------------------------
    @staticmethod
    def _labels(batch: Batch) -> torch.Tensor:
        """One-hots of the N+2 nodes (B, N+2, C+2): object classes, then the left and right wrist."""
        labels = batch.object_labels
        B, N, C = labels.shape
        wrists = torch.eye(C + 2, dtype=labels.dtype, device=labels.device)[C:].expand(B, 2, C + 2)
        return torch.cat([torch.cat([labels, labels.new_zeros(B, N, 2)], -1), wrists], 1)

    def _nodes(self, batch: Batch, human, objects) -> torch.Tensor:
        """Frames -> node inputs (B, T, N+2, w + L): [embedding, one-hot]."""
        B, T = objects.shape[:2]
        hands = human[:, :, self.hand_index].flatten(3)  # (B, T, 2, H_n·D)
        v = torch.cat([self.encode_objects(objects.flatten(3)), self.encode_hands(hands)], 2)
        labels = self._labels(batch)
        return torch.cat([v, labels[:, None].expand(B, T, *labels.shape[1:])], -1)

    def _run(self, batch, human, fingers, objects, target, hidden, t0, stage, posterior=None):
        """Frames (B, T, ...) -> outputs; ``posterior`` (B,) bool: the windows whose z comes from the
        posterior (training only; the prior's z elsewhere, as the release does)."""
        c = self.config
        B, T, N = objects.shape[:3]
        hidden = hidden or {}
        node_mask = torch.cat([batch.object_mask, batch.object_mask.new_ones(B, 2)], 1)  # (B, N+2)
        v = self._nodes(batch, human, objects)
        total = c.observed + c.future
        progress = ((t0 + torch.arange(T, device=v.device, dtype=v.dtype)) / total).view(1, T, 1, 1)
        progress = progress.expand(B, T, N + 2, 1)
        prior, hidden_prior = self.prior(v, node_mask, progress, hidden.get("prior"))
        mu, logvar = self.prior_head(prior).chunk(2, -1)  # (B, T, N+2, Z)
        new = {"prior": hidden_prior}
        aux = None
        if target is not None:
            post, new["posterior"] = self.posterior(self._nodes(batch, *target), node_mask, progress,
                                                    hidden.get("posterior"))  # fmt: skip
            mu_q, logvar_q = self.posterior_head(post).chunk(2, -1)
            # KL(prior ‖ posterior), as released; summed over z and steps, mean over windows and real nodes
            kl = 0.5 * (logvar_q - logvar) + (logvar.exp() + (mu - mu_q) ** 2) / (2 * logvar_q.exp()) - 0.5
            real = node_mask[:, None].to(kl.dtype)  # (B, 1, N+2)
            aux = self.kl_weight * (kl.sum(-1) * real).sum() / real.sum()
            use = posterior.view(B, 1, 1, 1) if posterior is not None else True
            mu, logvar = torch.where(use, mu_q, mu), torch.where(use, logvar_q, logvar)
        z = mu + torch.randn_like(mu) * (0.5 * logvar).exp()
        dec, new["decoder"] = self.decoder(v, node_mask, torch.cat([z, progress], -1), hidden.get("decoder"))
        g = self.decoder_out(dec, node_mask[:, None])  # (B, T, N+2, w)
        out = self._heads(batch, g, human, fingers, objects, stage, hidden, new)
        out.auxiliary_loss = aux
        return out, new

    def _heads(self, batch, g, human, fingers, objects, stage, hidden, new) -> BackboneOutput:
        c, heads = self.config, self.heads[stage]
        B, T, N = objects.shape[:3]
        labels = self._labels(batch)
        labelled = torch.cat([g, labels[:, None].expand(B, T, *labels.shape[1:])], -1)
        obj = heads["objects"](labelled[:, :, :N]).unflatten(-1, (c.markers, c.dims))
        obj = obj * batch.object_mask[:, None, :, None, None]
        hand = heads["hands"](labelled[:, :, N:]).unflatten(-1, (-1, c.dims))  # (B, T, 2, H_n, D)
        fed_hands = human[:, :, self.hand_index]  # (B, T, 2, H_n, D)
        hand_pos = (hand if stage == "reconstruction" else fed_hands + hand).detach()
        body_in = human.clone()
        body_in[:, :, self.hand_index] = hand_pos  # the other markers fed, the wrists of the output frame
        body_in = body_in.flatten(2)
        state = hidden.get("body")
        if state is None:
            state = _initial_state(self.body_init, body_in[:, 0], 2)
        body_h, new["body"] = self.body(body_in, state)  # (B, T, h)
        pose = human.new_zeros(B, T, c.num_joints, c.dims)
        pose = pose.index_copy(2, self.body_index, heads["body"](body_h).unflatten(-1, (-1, c.dims)))
        pose = pose.index_copy(2, self.hand_index.flatten(), hand.flatten(2, 3))
        finger_out = None
        if self.fingers is not None:
            finger_out = self._fingers(batch, fingers, objects, hand_pos, hidden, new)
            if stage == "forecast":
                finger_out = finger_out - fingers  # absolute angles as a displacement from the fed ones
        features = None
        if self.human_features is not None:
            g_h = self.human_features(torch.cat([g[:, :, N:].mean(2), body_h], -1))
            features = torch.cat([g[:, :, :N] * batch.object_mask[:, None, :, None], g_h[:, :, None]], 2)
        return BackboneOutput(objects=obj, human=pose, fingers=finger_out, features=features)

    def _fingers(self, batch, fingers, objects, hand_pos, hidden, new) -> torch.Tensor:
        """Absolute finger angles (B, T, 2, F_h) from the previous ones and a hand–object edge."""
        m = self.fingers
        B, T, N = objects.shape[:3]
        node_labels = self._labels(batch)
        labels, wrists = node_labels[:, :N], node_labels[:, None, N:].expand(B, T, 2, -1)
        score = self.finger_query @ torch.relu(m["key"](labels)).transpose(1, 2)  # (B, 2, N)
        mask = batch.object_mask[:, None, :]
        attention = torch.softmax(score.masked_fill(~mask, float("-inf")), -1)
        attention = torch.where(mask.any(-1, keepdim=True), attention, 0.0)  # no objects: no edge
        obj = torch.cat([m["object"](objects.flatten(3)), labels[:, None].expand(B, T, N, -1)], -1)  # (B, T, N, ·)
        hand = torch.cat([m["hand"](hand_pos.flatten(3)), wrists], -1)  # (B, T, 2, ·)
        edge = hand - torch.einsum("bsn,btnf->btsf", attention, obj)  # Σ_n a_sn (hand_s − object_n)
        outs = []
        for s in range(2):
            x = torch.cat([fingers[:, :, s], edge[:, :, s]], -1)  # (B, T, F_h + ·)
            state = hidden.get(f"fingers{s}")
            if state is None:
                state = _initial_state(m["init"][s], x[:, 0], 2)
            y, new[f"fingers{s}"] = m["gru"][s](x, state)
            outs.append(m["out"][s](y))
        return torch.stack(outs, 2)
