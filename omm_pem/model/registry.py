"""``build_model``: the network an :class:`~omm_pem.config.ExperimentConfig` names.

``"reference"`` is the paper's two-stage :class:`~omm_pem.model.BimanualForecaster`; the backbones
(``"mtgcn"``, ``"cahmp"``, ``"mod"``) come from ``omm_pem.adapters.build_backbone`` with the
modules retrofitted (``backbones.md``).
"""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING

from torch import nn

from .forecaster import BimanualForecaster

if TYPE_CHECKING:
    from ..config import ExperimentConfig

__all__ = ["build_model", "REFERENCE_MODULES"]

#: Module choices of the reference model: both modules, or neither (the paper's ablation).
REFERENCE_MODULES = ("none", "omm+pem")


def build_model(config: ExperimentConfig) -> nn.Module:
    """Build the model of ``config`` (freshly initialised; seed torch beforehand).

    Args:
        config (ExperimentConfig): ``model_name``, ``modules`` and the sizes in ``model`` (filled
            from the data by :func:`omm_pem.data.sources.fit_model_config`).

    Returns:
        nn.Module: called as ``model(batch, *, past, ground_truth_labels) -> ForecastOutput``.

    Raises:
        ConfigError: the reference model with ``"omm"`` or ``"pem"`` alone, or a backbone whose
            adapter cannot be imported.
    """
    from ..config import ConfigError  # the config imports the model package, not the reverse

    name, modules = config.model_name, config.modules
    if name == "reference":
        if modules not in REFERENCE_MODULES:
            raise ConfigError(
                f"modules: the reference model builds OMM and PEM together or neither; expected one "
                f"of {REFERENCE_MODULES}, got {modules!r} (use a backbone for one module alone)"
            )
        return BimanualForecaster(replace(config.model, use_modules=modules != "none"))
    try:
        from omm_pem.adapters import build_backbone
    except ImportError as exc:
        raise ConfigError(
            f"model_name: {name!r} needs omm_pem.adapters.build_backbone, which cannot be imported ({exc})"
        ) from None
    return build_backbone(name, modules, config.model)
