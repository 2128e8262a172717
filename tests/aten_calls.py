"""Record the ATen operators a block of code runs, for tests that count products, joins and copies."""

from __future__ import annotations

from typing import Any, NamedTuple

from torch.utils._python_dispatch import TorchDispatchMode


class Call(NamedTuple):
    """One operator call: the overload (e.g. ``torch.ops.aten.mm.default``), its positional
    arguments and its result."""

    func: Any
    args: tuple
    out: Any


class AtenCalls(TorchDispatchMode):
    """Within ``with AtenCalls() as calls:``, ``calls.seen`` lists every operator call in order,
    the backward pass's included when it runs inside the block."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: list[Call] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        self.seen.append(Call(func, args, out))
        return out
