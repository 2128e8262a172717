"""Random but well-formed batches at any size, for tests, shape checks and benchmarks.

The values follow the batch contract (padding, one object per hand, frozen masked object, zeroed
masked arm) without modelling real motion; use the synthetic generator for learnable data.
"""

from __future__ import annotations

import torch

from .batch import Batch

__all__ = ["random_batch"]


def random_batch(
    batch_size: int = 4,
    *,
    num_joints: int = 53,
    dims: int = 3,
    fingers: int = 19,
    num_objects: int = 8,
    markers: int = 4,
    num_classes: int = 20,
    bps_size: int = 512,
    observed: int = 10,
    future: int = 20,
    arm_index: torch.Tensor | None = None,
    min_objects: int = 1,
    seed: int = 0,
    dtype: torch.dtype = torch.float32,
) -> Batch:
    """A :class:`Batch` of random windows obeying the contract.

    Args:
        batch_size (int): B.
        num_joints, dims, fingers, num_objects, markers, num_classes, bps_size: sizes (J, D,
            finger angles per hand, N, K, C, P); ``fingers=0`` and ``bps_size=0`` leave them out.
        observed, future (int): T1, T2.
        arm_index (Tensor | None): (2, A) arm joints; defaults to the KIT MMM arms when J = 53,
            else joints [0, 1] and [2, 3].
        min_objects (int): fewest real objects per window (the rest of the N slots are padding).
        seed (int): generator seed.
        dtype (torch.dtype): floating dtype.

    Shape:
        see :class:`Batch`.
    """
    gen = torch.Generator().manual_seed(seed)
    B, J, D, N, K, T1, T = batch_size, num_joints, dims, num_objects, markers, observed, observed + future
    if arm_index is None:
        from ..skeleton import Skeleton

        arm_index = Skeleton.kit_mmm().arm_index if J == 53 else torch.tensor([[0, 1], [2, 3]])

    def rand(*shape):
        return torch.randn(*shape, generator=gen, dtype=dtype)

    counts = torch.randint(min(min_objects, N), N + 1, (B,), generator=gen)
    mask = torch.arange(N)[None] < counts[:, None]  # (B, N)
    human = rand(B, T, J, D).cumsum(1) * 0.5 + rand(B, 1, J, D) * 10
    objects = (rand(B, 1, N, 1, D) * 30 + rand(B, 1, N, K, D)).expand(B, T, N, K, D).clone()
    contact = torch.full((B, T, 2), N, dtype=torch.long)
    motion = torch.zeros(B, T, N, dtype=torch.bool)
    for b in range(B):  # a hand holds one object for a stretch; the object moves while held
        for hand in range(2):
            if counts[b] == 0 or torch.rand((), generator=gen) < 0.3:
                continue
            obj = int(torch.randint(int(counts[b]), (), generator=gen))
            if (contact[b, :, 1 - hand] == obj).any():
                continue
            start = int(torch.randint(T // 2, (), generator=gen))
            contact[b, start:, hand] = obj
            drift = rand(T - start, 1, D).cumsum(0)
            objects[b, start:, obj] = objects[b, start, obj] + drift
            motion[b, start:, obj] = True
    objects = torch.where(mask[:, None, :, None, None], objects, 0.0)
    side = torch.randint(2, (B,), generator=gen)
    labels = torch.zeros(B, N, num_classes, dtype=dtype)
    cls = torch.randint(1, num_classes, (B, N), generator=gen)
    labels.scatter_(2, cls[..., None], 1.0)
    labels = labels * mask[..., None]
    observed_human = human[:, :T1].clone()
    observed_objects = objects[:, :T1].clone()
    masked = torch.full((B,), -1, dtype=torch.long)
    for b in range(B):
        observed_human[b, :, arm_index[int(side[b])]] = 0.0
        held = contact[b, :T1, int(side[b])]
        held = held[held < N]
        if held.numel():
            masked[b] = held[0]
            observed_objects[b, :, held[0]] = observed_objects[b, 0, held[0]]
    fingers_all = observed_fingers = None
    if fingers:
        fingers_all = rand(B, T, 2, fingers) * 0.3
        observed_fingers = fingers_all[:, :T1].clone()
        observed_fingers[torch.arange(B), :, side] = 0.0
    bps = None
    if bps_size:
        bps = torch.rand(B, N, bps_size, generator=gen, dtype=dtype) * mask[..., None]
    return Batch(
        observed_human=observed_human, observed_objects=observed_objects, human=human, objects=objects,
        object_labels=labels, object_mask=mask, side=side, contact=contact, motion=motion,
        observed_fingers=observed_fingers, fingers=fingers_all, bps=bps,
        is_distractor=torch.zeros(B, N, dtype=torch.bool), masked_object=masked, observed_steps=T1,
        unit_mm=10.0, meta=[{"name": f"random/{seed}/{b}"} for b in range(B)],
    )  # fmt: skip
