"""Shared test settings: deterministic, single-threaded torch and small hypothesis budgets."""

from __future__ import annotations

import os

import torch
from hypothesis import HealthCheck, settings

torch.set_num_threads(int(os.environ.get("OMM_PEM_TEST_THREADS", "1")))

settings.register_profile(
    "omm-pem",
    max_examples=int(os.environ.get("OMM_PEM_HYPOTHESIS_EXAMPLES", "25")),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    derandomize=True,
)
settings.load_profile("omm-pem")
