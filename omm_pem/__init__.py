"""omm-pem: the Object Motion Module and the Pose Ensemble Module as plug-in components."""

from .allocator import (
    exec_with_hugepages,
    exec_with_malloc_tunables,
    hugepage_setting,
    hugepages_on_request,
    malloc_tunables,
    map_large_blocks,
)
from .bps import BasisPointSet
from .checkpoint import load_checkpoint
from .config import ExperimentConfig, preset
from .data.batch import Batch, validate_batch
from .evaluate import Results, load_results, render_results_markdown, write_results
from .grabnet import GrabNetRefiner
from .graph_gru import GraphGRU, complete_graph_edge_index, edge_messages
from .gru_recompute import gru_sequence
from .losses import ForecastLoss
from .masking import UnimanualObservation, frozen_frame, mask_unimanual
from .metrics import MetricAccumulator
from .model import BimanualForecaster, CompiledForecaster, ForecasterConfig, ForecastOutput, StageOutput
from .model.compiled import shared_equal_constants
from .model.registry import build_model
from .omm import ObjectMotionModule, OMMOutput, omm_gate
from .pem import ContactClassifier, PEMOutput, PoseEnsembleModule
from .skeleton import LEFT, RIGHT, Skeleton

__version__ = "0.1.0"

__all__ = [
    "ObjectMotionModule",
    "OMMOutput",
    "omm_gate",
    "PoseEnsembleModule",
    "PEMOutput",
    "ContactClassifier",
    "GrabNetRefiner",
    "GraphGRU",
    "complete_graph_edge_index",
    "edge_messages",
    "gru_sequence",
    "BimanualForecaster",
    "CompiledForecaster",
    "shared_equal_constants",
    "ForecasterConfig",
    "ForecastOutput",
    "StageOutput",
    "ForecastLoss",
    "ExperimentConfig",
    "preset",
    "build_model",
    "load_checkpoint",
    "map_large_blocks",
    "exec_with_hugepages",
    "exec_with_malloc_tunables",
    "malloc_tunables",
    "hugepages_on_request",
    "hugepage_setting",
    "Batch",
    "validate_batch",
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
