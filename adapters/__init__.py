"""Backbones that carry the OMM and the PEM: the protocol, the one-call adapter, MTGCN, CAHMP, Mod.

Installed as ``omm_pem.adapters``. :func:`build_backbone` is what the trainer's registry calls::

    from omm_pem.adapters import build_backbone
    model = build_backbone("cahmp", "omm+pem", ForecasterConfig())  # model(batch) -> ForecastOutput

A user's own forecaster gains the modules through :func:`wrap` once it implements
:class:`Backbone` (``examples/wrap_your_decoder.py``, ``docs/adapters.md``).
"""

from __future__ import annotations

from torch import nn

from omm_pem.model.config import ForecasterConfig

from .base import Backbone, BackboneError, BackboneOutput, attach_loss, check_backbone
from .cahmp import CAHMP
from .mod import Mod
from .mtgcn import MTGCN
from .wrap import MODULE_CHOICES, AdaptedForecaster, wrap

__all__ = [
    "Backbone",
    "BackboneOutput",
    "BackboneError",
    "check_backbone",
    "AdaptedForecaster",
    "wrap",
    "attach_loss",
    "build_backbone",
    "BACKBONES",
    "MODULE_CHOICES",
    "MTGCN",
    "CAHMP",
    "Mod",
]

#: Backbone classes by the name ``--model`` takes.
BACKBONES: dict[str, type[nn.Module]] = {"mtgcn": MTGCN, "cahmp": CAHMP, "mod": Mod}


def build_backbone(name: str, modules: str, config: ForecasterConfig) -> AdaptedForecaster:
    """A backbone at ``config``'s sizes, with the OMM and/or the PEM plugged in (or neither).

    Args:
        name (str): ``"mtgcn"``, ``"cahmp"`` or ``"mod"`` (the reference model is
            :class:`~omm_pem.model.BimanualForecaster`).
        modules (str): ``"none"`` (the published backbone), ``"omm"``, ``"pem"`` or ``"omm+pem"``.
        config (ForecasterConfig): data sizes and widths; ``use_modules`` is ignored here.

    Returns:
        AdaptedForecaster: ``model(batch, *, past, ground_truth_labels) -> ForecastOutput``.

    Example:
        >>> cfg = ForecasterConfig(num_objects=3, bps_size=0, observed=2, future=3, hidden=16,
        ...                        head_hidden=8, refiner_hidden=8, refiner_width=8)
        >>> build_backbone("mtgcn", "omm", cfg).backbone.autoregressive
        False
    """
    if name not in BACKBONES:
        raise ValueError(f"name: unknown backbone {name!r}; expected one of {sorted(BACKBONES)}")
    if modules not in MODULE_CHOICES:
        raise ValueError(f"modules: expected one of {MODULE_CHOICES}, got {modules!r}")
    backbone = BACKBONES[name](config, features=modules != "none")
    return wrap(backbone, modules, config)
