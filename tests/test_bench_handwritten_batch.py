"""benchmarks/bench_handwritten_batch.py computes what bench_handwritten.py computes: the
batch-major peer of issue 21's target 1 against the per-run hand-written loop."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
import _common  # noqa: E402
import bench_handwritten_batch as batch  # noqa: E402


def test_batch_major_loop_equals_the_per_run_loop():
    """Final states, settling times and final norms of 40 target-1 runs over 10 s equal the
    per-run loop's, with chunks that do not divide the batch (3 chunks of 16, the last 8):
    the same operations in the same order, so equal to the last bit."""
    chk = batch.check_against_hand(40, 10.0, chunk=16)
    assert chk["max_abs_diff_state"] == 0.0, chk
    assert chk["settling_equal"] == 40, chk
    assert chk["max_rel_diff_final_norm"] == 0.0, chk
    _, _, x0, _ = _common.problem(40)
    _, settling, _, _ = batch.run_batch(x0, 10.0, 1e-3, chunk=16)
    assert np.isfinite(settling).sum() >= 20  # settling times are compared, not only infs
