"""Shared pytest set-up: JAX on the CPU, its persistent compilation cache on for repeated runs."""

import os
from pathlib import Path

from dexjax.gl import set_default_gl_backend

os.environ.setdefault("JAX_PLATFORMS", "cpu")
set_default_gl_backend()  # the same offscreen backend as `dexjax` (render tests skip without one)

import jax
import pytest

jax.config.update("jax_compilation_cache_dir", str(Path.home() / ".cache" / "dexjax-jax"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

REPO = Path(__file__).resolve().parents[1]
REAL_SEQUENCE = REPO / "assets" / "data" / "human_hand_right_mediapipe_621x21x3.npy"  # shipped


@pytest.fixture()
def plt():
    """matplotlib.pyplot on the Agg backend; every figure closed afterwards."""
    mpl = pytest.importorskip("matplotlib")
    mpl.use("Agg")
    import matplotlib.pyplot as plt

    yield plt
    plt.close("all")
