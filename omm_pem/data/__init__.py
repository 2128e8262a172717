"""Data: canonical recordings, loaders, the synthetic generator, windows and batches."""

from .batch import Batch, validate_batch
from .bench_data import benchmark_windowing
from .dataset import WindowDataset, collate_windows, make_loader, set_loader_epoch
from .kit_mocap import load_dataset as load_kit_mocap
from .kit_mocap import load_recording as load_kit_mocap_recording
from .kit_rgbd import BimacsFormatError, majority_contact
from .kit_rgbd import load_dataset as load_kit_rgbd
from .kit_rgbd import load_recording as load_kit_rgbd_recording
from .load_result import LoadResult
from .mmm import MMMFormatError, parse_mmm
from .mmm_writer import write_mmm
from .resample import resample
from .sequence import CONTACT_SOURCES, ObjectMesh, Sequence
from .sources import DatasetSplits, build_datasets, fit_model_config
from .synthetic import SyntheticConfig, benchmark_generation, generate_dataset, generate_sequence
from .windows import WindowConfig, centre, uncentre

__all__ = [
    "Batch", "validate_batch", "Sequence", "ObjectMesh", "CONTACT_SOURCES", "LoadResult",
    "load_kit_rgbd", "load_kit_rgbd_recording", "majority_contact", "BimacsFormatError",
    "WindowConfig", "WindowDataset", "collate_windows", "make_loader", "set_loader_epoch",
    "resample", "centre", "uncentre", "benchmark_windowing",
    "load_kit_mocap", "load_kit_mocap_recording", "MMMFormatError", "parse_mmm", "write_mmm",
    "SyntheticConfig", "generate_sequence", "generate_dataset", "benchmark_generation",
    "DatasetSplits", "build_datasets", "fit_model_config",
]
