"""examples/wrap_your_decoder.py runs: a user's GRU forecaster gains the OMM and the PEM through the protocol."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "wrap_your_decoder.py"


@pytest.fixture(scope="module")
def example():
    spec = importlib.util.spec_from_file_location("wrap_your_decoder", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_example_trains_and_keeps_gated_objects_still(example):
    result = example.main(steps=8)
    assert result["parameters"] > result["backbone_parameters"] > 0  # the modules were added
    assert result["losses"][-1] < result["losses"][0]
    assert result["gated"] > 0 and result["gated_still"]


def test_the_example_forecaster_is_short(example):
    """The point of the protocol: a forecaster of about 30 lines carries the modules."""
    lines = [line for line in EXAMPLE.read_text(encoding="utf-8").split("class TinyGRU")[1].split("\ndef main")[0]
             .splitlines() if line.strip()]  # fmt: skip
    assert len(lines) <= 36


def test_a_broken_forecaster_is_refused_at_wrap_time(example):
    from omm_pem.adapters import BackboneError, wrap

    from omm_pem.model import ForecasterConfig

    config = ForecasterConfig(num_objects=4, bps_size=8, observed=3, future=2, head_hidden=8,
                              refiner_hidden=8, refiner_width=8)  # fmt: skip

    class WithoutHuman(example.TinyGRU):
        def encode(self, *args, **kwargs):
            out, state = super().encode(*args, **kwargs)
            out.features = out.features[:, :-1]  # forgot the human node
            return out, state

    torch.manual_seed(0)
    with pytest.raises(BackboneError, match=r"features: expected shape \(2, 5, 32\) \(B, N\+1, F\)"):
        wrap(WithoutHuman(config), "omm+pem", config)
