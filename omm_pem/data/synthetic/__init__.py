"""The synthetic bimanual-kitchen generator: the library's embedded default dataset.

A procedural body carrying the 53 KIT MMM markers (and 19 finger angles per hand), two arms driven
by analytic inverse kinematics, and nine kitchen tasks modelled on the KIT main actions in which the
hands cooperate: one holds the bowl while the other stirs, one steadies the cucumber while the
other cuts. Objects are trimesh meshes with four markers each, carried rigidly while held and
exactly still otherwise; contacts and per-hand actions are annotated. Everything is seeded.

Example:
    >>> from omm_pem.data.synthetic import generate_sequence
    >>> seq = generate_sequence("Stir", seed=0, subject=1)
    >>> seq.human.shape[1:], seq.objects.shape[2:]
    ((53, 3), (4, 3))
"""

from __future__ import annotations

from .api import benchmark_generation, generate_dataset
from .config import SyntheticConfig
from .generator import generate_sequence
from .tasks import TASKS

__all__ = ["TASKS", "SyntheticConfig", "generate_sequence", "generate_dataset", "benchmark_generation"]
