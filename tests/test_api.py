"""The public API: names that must stay, docstrings that say what they compute, a fast import."""

from __future__ import annotations

import inspect
import subprocess
import sys

import omm_pem

#: Names the library promises; removing one from ``omm_pem.__all__`` is a breaking change.
PROMISED = {
    "ObjectMotionModule", "OMMOutput", "omm_gate", "PoseEnsembleModule", "PEMOutput", "ContactClassifier",
    "GrabNetRefiner", "BasisPointSet", "GraphGRU", "complete_graph_edge_index", "Skeleton", "mask_unimanual",
    "BimanualForecaster", "ForecasterConfig", "ForecastOutput", "StageOutput", "ForecastLoss", "Batch",
    "validate_batch", "MetricAccumulator",
}

#: The paper's components: their docstrings cite the equations they implement.
EQUATIONS = {
    "ObjectMotionModule": ["eqs. 2", "10"], "omm_gate": ["eqs. 4 and 12"], "PoseEnsembleModule": ["eqs. 5", "13"],
    "ContactClassifier": ["eqs. 5, 13"], "GrabNetRefiner": ["eqs. 7, 15"], "GraphGRU": ["eqs. 1, 9"],
}


def test_promised_names_are_exported():
    missing = PROMISED - set(omm_pem.__all__)
    assert not missing, f"removed from omm_pem.__all__: {sorted(missing)}"
    for name in omm_pem.__all__:
        assert hasattr(omm_pem, name), name


def test_every_public_callable_is_documented():
    for name in omm_pem.__all__:
        obj = getattr(omm_pem, name)
        if callable(obj):
            doc = inspect.getdoc(obj)
            assert doc and len(doc) > 20, f"{name} has no docstring"


def test_components_document_equations_args_and_shapes():
    for name, cites in EQUATIONS.items():
        obj = getattr(omm_pem, name)
        doc = inspect.getdoc(obj)
        assert all(c in doc for c in cites), f"{name} docstring lacks {cites}"
        assert "Args:" in doc and "Shape" in doc, f"{name} docstring lacks Args:/Shape:"
        module_doc = inspect.getdoc(sys.modules[obj.__module__])
        assert "Razali" in module_doc or "Prokudin" in module_doc or "Taheri" in module_doc


def test_import_does_not_pull_heavy_optional_packages(tmp_path):
    code = "import sys, omm_pem; print(any(m.split('.')[0] in ('matplotlib', 'tensorboard') for m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=tmp_path)
    assert out.stdout.strip() == "False"


def test_adapters_subpackage_is_installed(tmp_path):
    # run outside the checkout, so the installed package is imported, as a user would
    cmd = [sys.executable, "-c", "import omm_pem.adapters"]
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
