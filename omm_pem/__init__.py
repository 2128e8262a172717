"""omm-pem: the Object Motion Module and the Pose Ensemble Module as plug-in components."""

from .bps import BasisPointSet
from .masking import UnimanualObservation, frozen_frame, mask_unimanual
from .skeleton import LEFT, RIGHT, Skeleton

__version__ = "0.1.0"

__all__ = [
    "BasisPointSet",
    "LEFT",
    "RIGHT",
    "Skeleton",
    "UnimanualObservation",
    "frozen_frame",
    "mask_unimanual",
]
