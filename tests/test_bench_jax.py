"""benchmarks/bench_jax.py computes what nhstab computes: the JAX peer of target 1 (runs only
where the optional ``bench`` extra, jax, is installed)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("jax", reason="needs the bench extra: pip install -e '.[bench]'")

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
import bench_jax  # noqa: E402


@pytest.mark.slow  # ~20 s: jax import and compile, nhstab kernel load
def test_jax_peer_agrees_with_nhstab_simulate():
    """Final states, w_hat, settling times and final norms of 12 target-1 runs over 10 s equal
    nhstab.simulate's (states to 1e-9: the same arithmetic up to rounding order)."""
    chk = bench_jax.check(12, 10.0, 1e-3)
    assert chk["agree"], chk
    _, _, x0, _ = bench_jax._common.problem(12)
    _, settling, _, _ = bench_jax.run_jax(bench_jax.make_loop(10.0, 1e-3), x0)
    assert np.isfinite(settling).sum() >= 6  # settling times are compared, not only infs
