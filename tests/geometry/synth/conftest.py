"""Frames shared by the renderer's tests: full resolution, many objects (occlusions, truncations)."""

from __future__ import annotations

import numpy as np
import pytest

from geometry.synth.render import render_frame
from geometry.synth.settings import SynthSettings


@pytest.fixture(scope="package")
def frames() -> list:
    """Full-resolution frames with many objects (occlusions, truncations)."""
    settings = SynthSettings()
    out = []
    seed = 0
    while len(out) < 3:
        frame = render_frame(np.random.default_rng([123, seed]), settings)
        seed += 1
        if frame.scene.num_objects >= 5:
            out.append(frame)
    return out
