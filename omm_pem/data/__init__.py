"""Data: canonical recordings, loaders, the synthetic generator, windows and batches."""

from .batch import Batch, validate_batch
from .kit_rgbd import BimacsFormatError, majority_contact
from .kit_rgbd import load_dataset as load_kit_rgbd
from .kit_rgbd import load_recording as load_kit_rgbd_recording
from .load_result import LoadResult
from .sequence import CONTACT_SOURCES, ObjectMesh, Sequence

__all__ = [
    "Batch", "validate_batch", "Sequence", "ObjectMesh", "CONTACT_SOURCES", "LoadResult",
    "load_kit_rgbd", "load_kit_rgbd_recording", "majority_contact", "BimacsFormatError",
]
