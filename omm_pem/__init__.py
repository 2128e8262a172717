"""omm-pem: the Object Motion Module and the Pose Ensemble Module as plug-in components."""

from .bps import BasisPointSet
from .evaluate import Results, load_results, render_results_markdown, write_results
from .masking import UnimanualObservation, frozen_frame, mask_unimanual
from .metrics import MetricAccumulator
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
    # omm_pem.evaluate.evaluate is not re-exported: the name would hide the module
    "MetricAccumulator",
    "Results",
    "load_results",
    "render_results_markdown",
    "write_results",
]
