"""Shape and dtype checks shared by the modules' ``forward`` methods.

They look at shapes and dtypes only, never at values, so they cost no device synchronisation.
Every message names the argument, what was received and what was expected.
"""

from __future__ import annotations

import torch

__all__ = ["check_dims", "check_bool_mask", "check_same", "check_long"]


def check_dims(
    name: str,
    tensor: torch.Tensor,
    ndim: int,
    layout: str,
    last: int | None = None,
) -> None:
    """Require ``tensor`` to be a floating tensor of rank ``ndim`` (and last size ``last``)."""
    if not isinstance(tensor, torch.Tensor):
        raise ValueError(f"{name}: expected a tensor of shape {layout}, got {type(tensor).__name__}")
    if tensor.dim() != ndim:
        raise ValueError(f"{name}: expected shape {layout}, got {tuple(tensor.shape)}")
    if not tensor.is_floating_point():
        raise ValueError(f"{name}: expected a floating tensor, got dtype {tensor.dtype}")
    if last is not None and tensor.shape[-1] != last:
        raise ValueError(
            f"{name}: expected shape {layout} with last size {last}, got {tuple(tensor.shape)}"
        )


def check_bool_mask(name: str, tensor: torch.Tensor, ndim: int, layout: str) -> None:
    """Require a bool tensor of rank ``ndim``."""
    if not isinstance(tensor, torch.Tensor) or tensor.dtype != torch.bool:
        got = tensor.dtype if isinstance(tensor, torch.Tensor) else type(tensor).__name__
        raise ValueError(f"{name}: expected a bool tensor of shape {layout}, got {got}")
    if tensor.dim() != ndim:
        raise ValueError(f"{name}: expected shape {layout}, got {tuple(tensor.shape)}")


def check_long(name: str, tensor: torch.Tensor, ndim: int, layout: str) -> None:
    """Require an int64 tensor of rank ``ndim``."""
    if not isinstance(tensor, torch.Tensor) or tensor.dtype != torch.long:
        got = tensor.dtype if isinstance(tensor, torch.Tensor) else type(tensor).__name__
        raise ValueError(f"{name}: expected a long tensor of shape {layout}, got {got}")
    if tensor.dim() != ndim:
        raise ValueError(f"{name}: expected shape {layout}, got {tuple(tensor.shape)}")


def check_same(what: str, **shapes: torch.Size | tuple[int, ...]) -> None:
    """Require the given leading shapes to agree, e.g. the same (B, N) across arguments."""
    items = list(shapes.items())
    first_name, first = items[0]
    for name, shape in items[1:]:
        if tuple(shape) != tuple(first):
            raise ValueError(
                f"{name}: expected {what} = {tuple(first)} as in {first_name}, got {tuple(shape)}"
            )
