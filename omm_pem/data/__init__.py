"""Data: canonical recordings, loaders, the synthetic generator, windows and batches."""

from .batch import Batch, validate_batch
from .sequence import CONTACT_SOURCES, ObjectMesh, Sequence

__all__ = ["Batch", "validate_batch", "Sequence", "ObjectMesh", "CONTACT_SOURCES"]
