"""What every inference backend provides: named float32 inputs in, named numpy outputs out.

A backend owns one compiled network (an onnxruntime session, an OpenVINO compiled model) and
nothing else: the :class:`service.inference.detector.Detector` above it keeps the input policy, the
post-processing and the geometry common to all backends, so switching backends can only change
what the network computes, never how its outputs are read.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from geometry.errors import GeometryError


class ModelError(GeometryError):
    """The ONNX file is missing, unreadable or does not follow the contract of docs/CONTRACTS.md."""


class BackendUnavailable(ModelError):
    """The backend's runtime is not installed or cannot run on this machine."""


@dataclass(frozen=True)
class BackendOptions:
    """Knobs every backend understands (from :class:`service.settings.ServiceSettings`)."""

    intra_op_threads: int = 2
    inter_op_threads: int = 1
    max_concurrent: int = 1
    # onnxruntime's CPU memory arena keeps the largest request's peak for the life of the process
    arena: bool = False
    # OpenVINO: input shapes that get a compile with the shape fixed (each costs about 100 MB for lite)
    static_shapes: int = 2


@dataclass(frozen=True)
class BackendInfo:
    """What /v1/model reports under ``backend``: the name, the arithmetic, the file actually run."""

    name: str
    precision: str  # "fp32", "int8" or "bf16"
    runtime: str  # library and version, e.g. "onnxruntime 1.32.0"
    file: str
    details: dict = field(default_factory=dict)

    def public(self) -> dict:
        return {"name": self.name, "precision": self.precision, "runtime": self.runtime,
                "file": Path(self.file).name, **self.details}


class Backend(Protocol):
    """One loaded network. ``run`` must be safe to call from several threads at once."""

    info: BackendInfo
    metadata: dict[str, str]  # the ONNX metadata_props of the graph that was loaded
    input_names: list[str]
    output_names: list[str]

    def run(self, feeds: dict[str, np.ndarray], outputs: list[str]) -> list[np.ndarray]:
        """The named outputs for ``feeds`` (float32 (1, 3, H, W) per input name)."""
        ...


__all__ = ["Backend", "BackendInfo", "BackendOptions", "BackendUnavailable", "ModelError"]
