from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sparsebtf.directions import ring_set
from sparsebtf.synth import SynthSource

REFERENCE = Path(__file__).resolve().parents[1].parent / "shared" / "reference-data"


@pytest.fixture
def small_light():
    return ring_set("test-light", [0, 30, 60], [1, 4, 6])


@pytest.fixture
def small_view():
    return ring_set("test-view", [0, 45], [1, 5])


@pytest.fixture
def tiny_source(small_light, small_view):
    """7 x 9 texels (not a multiple of the 4-texel test patch), 11 lights x 6 views."""
    return SynthSource("leather", (7, 9), small_light, small_view, seed=3)


@pytest.fixture
def reference_dir():
    if not REFERENCE.exists():
        pytest.skip("../shared/reference-data is not present in this clone")
    return REFERENCE


@pytest.fixture
def rng():
    return np.random.default_rng(1234)
