"""``ForecasterConfig``: the sizes and switches that build a :class:`BimanualForecaster`."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any

from ..skeleton import Skeleton

__all__ = ["ForecasterConfig"]

_KIT = Skeleton.kit_mmm()


@dataclass
class ForecasterConfig:
    """Sizes of the data and widths of the reference model.

    The defaults are the KIT MoCap sizes (53 markers × 3 + 2 × 19 finger angles, 8 object slots of
    4 markers, 20 classes, 10 + 20 steps) and widths that give about 3.0 M parameters, as in the
    paper. :meth:`from_skeleton` takes the sizes from a dataset.

    Attributes:
        num_joints, dims, fingers: J, D and finger angles per hand (0: none).
        num_objects, markers, num_classes: N slots, K markers per object, C class one-hot width.
        arm_index: joint indices of the left and right arm (``Skeleton.arm_index``).
        bps_size: P, Basis Point Set length (0: off).
        observed, future: T1 and T2.
        node_dim: width of the node encodings v_j (φ).
        hidden: width of the graph GRU state g_j.
        head_hidden: hidden width of the MLP heads (φ_c1, φ_p, φ_c2, Ψ).
        refiner_hidden, refiner_width, refiner_centre: the refiner Φ (``GrabNetRefiner``).
        use_modules: build the OMM and the PEM; False gives the paper's "w/o OMM + PEM" ablation
            (plain MLP heads).
        bimanual_input: no reconstruction stage; forecast from the observed bimanual past.
        tau: Gumbel-Softmax temperature.
        teacher_forcing: feed the true previous frame while training the forecasting stage (the
            decoding then runs as one batched call over all future steps).
        message: graph message passing, ``"dense"`` or ``"pyg"``.
        pack_objects: padded object slots cost no work: Φ runs on the real objects only, and in
            training so do the OMM's φ_c1 and φ_p and the contact classifier φ_c2.
        bps_table: Φ takes its products with each window's BPS once per object
            (``PoseEnsembleModule(bps_table=True)``); False repeats them for every frame and side.
        pose_table: Φ takes its products with each frame's pose once for all of the frame's
            (side, object) pairs (``PoseEnsembleModule(pose_table=True)``); False repeats them.
        lean_gru: in training on a CPU, the graph GRUs run with their backward pass written out,
            keeping the r, z and n gates of each step for it (the n third of the recurrent
            product is taken again) instead of the seven tensors per step that ``nn.GRU``
            records (``GraphGRU(lean=True)``): less memory at about the same speed; the results
            are the same to rounding. False runs ``nn.GRU``.
        recompute_gru: the graph GRUs keep only their inputs and outputs for the backward pass
            and recompute their gates there (``GraphGRU(recompute=True)``): less memory in
            training for some more time; the results are the same. Off by default: on a GPU,
            PyTorch's fused GRU is faster.
        recompute_refiner: the refiner Φ keeps only its inputs for the backward pass and runs
            again there (``GrabNetRefiner(recompute=True)``): less memory in training for one more
            forward pass of Φ; the results are the same. Off by default.
        lean_refiner: in training, Φ's blocks keep only their first product's output for the
            inner layer and take its activation and second product again in the backward pass
            (``GrabNetRefiner(lean=True)``): 85 MB less kept for a batch-128 step of the default
            model, for one product per block (2–3 % of a step's time on the development machine);
            the results are the same bit for bit on a CPU. False keeps them.
    """

    num_joints: int = 53
    dims: int = 3
    fingers: int = 19
    num_objects: int = 8
    markers: int = 4
    num_classes: int = 20
    arm_index: tuple[tuple[int, ...], tuple[int, ...]] = field(
        default_factory=lambda: tuple(tuple(row) for row in _KIT.arm_index.tolist())
    )
    bps_size: int = 512
    observed: int = 10
    future: int = 20
    node_dim: int = 128
    hidden: int = 256
    head_hidden: int = 256
    refiner_hidden: int = 128
    refiner_width: int = 256
    refiner_centre: str = "xyz"
    use_modules: bool = True
    bimanual_input: bool = False
    tau: float = 1.0
    teacher_forcing: bool = True
    message: str = "dense"
    pack_objects: bool = True
    bps_table: bool = True
    pose_table: bool = True
    lean_gru: bool = True
    recompute_gru: bool = False
    recompute_refiner: bool = False
    lean_refiner: bool = True

    def __post_init__(self) -> None:
        self.arm_index = tuple(tuple(int(i) for i in row) for row in self.arm_index)
        if len(self.arm_index) != 2 or len(self.arm_index[0]) != len(self.arm_index[1]):
            raise ValueError(f"arm_index: expected two rows of equal length, got {self.arm_index}")
        for name in ("num_joints", "dims", "num_objects", "markers", "num_classes", "observed",
                     "future", "node_dim", "hidden", "head_hidden"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected a positive integer, got {value!r}")
        if any(not 0 <= i < self.num_joints for row in self.arm_index for i in row):
            raise ValueError(f"arm_index: indices must lie in [0, {self.num_joints}), got {self.arm_index}")
        if self.message not in ("dense", "pyg"):
            raise ValueError(f"message: expected 'dense' or 'pyg', got {self.message!r}")

    @classmethod
    def from_skeleton(cls, skeleton: Skeleton, **overrides: Any) -> ForecasterConfig:
        """Sizes from a skeleton (J, D, fingers, arms); everything else from ``overrides``."""
        return cls(
            num_joints=skeleton.num_joints,
            dims=skeleton.dims,
            fingers=skeleton.num_fingers,
            arm_index=tuple(tuple(row) for row in skeleton.arm_index.tolist()),
            **overrides,
        )

    def to_dict(self) -> dict[str, Any]:
        """Plain data, for YAML and checkpoints."""
        data = asdict(self)
        data["arm_index"] = [list(row) for row in self.arm_index]
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ForecasterConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError``."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"config: unknown keys {unknown}; expected some of {sorted(known)}")
        return cls(**data)
