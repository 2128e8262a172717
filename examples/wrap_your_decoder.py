"""Give your own forecaster the OMM and the PEM: implement the backbone protocol, then ``wrap`` it.

``TinyGRU`` below is a user's small forecaster: every entity (objects, then the human) is a track
of a GRU shared over the entities, and two Linear heads decode displacements. To carry the
modules it only has to say that it is autoregressive, give its feature width, and return its
features and its heads' outputs from ``start`` (encode the past) and ``step`` (one fed-back frame).
It has no ``reconstruct``, so it forecasts from the unimanual observation directly.

Run it: ``python examples/wrap_your_decoder.py`` (a few seconds on a CPU).
"""

from __future__ import annotations

import torch
from omm_pem.adapters import BackboneOutput, wrap
from torch import nn

from omm_pem.data.random_batch import random_batch
from omm_pem.losses import ForecastLoss
from omm_pem.model import ForecasterConfig


class TinyGRU(nn.Module):
    """A user's forecaster: a GRU track per entity and Linear heads for displacements."""

    autoregressive = True

    def __init__(self, c: ForecasterConfig, width: int = 32) -> None:
        super().__init__()
        self.c, self.feature_dim = c, width
        pose = c.num_joints * c.dims + 2 * c.fingers
        self.embed_objects = nn.Linear(c.markers * c.dims + c.num_classes, width)
        self.embed_human = nn.Linear(pose, width)
        self.gru = nn.GRU(width, width, batch_first=True)
        self.object_head, self.human_head = nn.Linear(width, c.markers * c.dims), nn.Linear(width, pose)

    def encode(self, batch, human, fingers, objects, h=None):
        B, T, N = objects.shape[:3]
        labels = batch.object_labels[:, None].expand(B, T, N, -1)
        pose = human.flatten(2) if fingers is None else torch.cat([human.flatten(2), fingers.flatten(2)], -1)
        v = torch.cat([self.embed_objects(torch.cat([objects.flatten(3), labels], -1)),
                       self.embed_human(pose)[:, :, None]], 2)  # (B, T, N+1, W)  # fmt: skip
        g, h = self.gru(v.transpose(1, 2).reshape(B * (N + 1), T, -1), h)
        g = g[:, -1].view(B, N + 1, -1)  # (B, N+1, W): the features the heads read
        c, out = self.c, self.human_head(g[:, -1])
        JD = c.num_joints * c.dims
        return BackboneOutput(
            objects=self.object_head(g[:, :-1]).unflatten(-1, (c.markers, c.dims)),  # φ_p: displacements
            human=out[:, :JD].unflatten(-1, (c.num_joints, c.dims)),  # Ψ
            fingers=out[:, JD:].unflatten(-1, (2, c.fingers)) if c.fingers else None,
            features=g,
        ), (batch, h)

    def start(self, batch, human, fingers, objects, memory=None):
        return self.encode(batch, human, fingers, objects)

    def step(self, state, human, fingers, objects):
        batch, h = state
        return self.encode(batch, human[:, None], None if fingers is None else fingers[:, None], objects[:, None], h)


def main(steps: int = 20, seed: int = 0) -> dict:
    """Train the wrapped forecaster briefly on random windows and check that gated objects stay still."""
    torch.manual_seed(seed)
    config = ForecasterConfig(num_objects=4, bps_size=32, observed=5, future=5, head_hidden=32,
                              refiner_hidden=32, refiner_width=32)  # fmt: skip
    model = wrap(TinyGRU(config), "omm+pem", config)  # checks the protocol on a probe batch
    batch = random_batch(8, num_objects=4, bps_size=32, observed=5, future=5, seed=seed)
    loss_fn = ForecastLoss(torch.tensor(config.arm_index))
    optimiser = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(steps):
        optimiser.zero_grad()
        loss = loss_fn(model(batch), batch)["total"]
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    with torch.no_grad():
        forecast = model.eval()(batch).forecast
    frames = torch.cat([batch.observed_objects[:, -1:], forecast.objects], 1)
    gated = (forecast.alpha == 0) & batch.object_mask[:, None]
    still = (frames[:, 1:] == frames[:, :-1]).flatten(3).all(-1)  # bit for bit
    return {
        "parameters": model.num_parameters(),
        "backbone_parameters": sum(p.numel() for p in model.backbone.parameters()),
        "losses": losses,
        "gated": int(gated.sum()),
        "gated_still": bool(still[gated].all()),
    }


if __name__ == "__main__":
    result = main()
    print(f"TinyGRU: {result['backbone_parameters']:,} parameters; with OMM + PEM {result['parameters']:,}")
    print(f"loss {result['losses'][0]:.2f} -> {result['losses'][-1]:.2f}")
    print(f"{result['gated']} gated object-steps, all bitwise still: {result['gated_still']}")
