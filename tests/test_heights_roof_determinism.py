"""Roof planes and roof types are reproducible: across runs, processes and thread counts."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.heights import HeightsParams
from pipeline.heights.roof import fit_planes, resolve_backend

ROOT = Path(__file__).resolve().parents[1]

# Noisy gable + step roofs; prints every plane (a, b, inliers) of 6 buildings as JSON.
_SCRIPT = """
import json, sys
import numpy as np
import pytest
sys.path.insert(0, {root!r})
from pipeline.heights import HeightsParams
from pipeline.heights.roof import fit_planes
out = []
for b in range(6):
    rng = np.random.default_rng(b)
    x = rng.uniform(-8, 8, 800); y = rng.uniform(-6, 6, 800)
    z = np.maximum(0, 4 - np.abs(y) * rng.uniform(0.2, 1)) + np.where(x > rng.uniform(0, 6), 1.5, 0)
    z = z + rng.normal(0, rng.uniform(0.02, 0.4), x.size)
    planes = fit_planes(np.c_[x, y, z], pixel_area_m2=0.05, params=HeightsParams(), seed=b)
    out.append([[p.a, p.b, p.c, p.inliers.tolist()] for p in planes])
print(json.dumps(out))
"""


def _planes_in_subprocess(threads: int) -> list:
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), OPENBLAS_NUM_THREADS=str(threads))
    res = subprocess.run(
        [sys.executable, "-c", _SCRIPT.format(root=str(ROOT))],
        env=env, capture_output=True, text=True, check=True, timeout=120,
    )  # fmt: skip
    return json.loads(res.stdout)


def test_default_backend_is_the_reproducible_one() -> None:
    assert resolve_backend(HeightsParams().plane_backend) == "numpy"


@pytest.mark.slow
def test_planes_identical_across_processes_and_thread_counts() -> None:
    a = _planes_in_subprocess(1)
    b = _planes_in_subprocess(2)
    assert sum(len(p) for p in a) >= 6  # the roofs have planes to find
    assert a == b  # bit-identical coefficients and inlier sets


def test_planes_identical_across_calls_and_seeded_by_caller() -> None:
    rng = np.random.default_rng(3)
    x, y = rng.uniform(-5, 5, 800), rng.uniform(-5, 5, 800)
    z = np.where(y > 0, 3 - 0.5 * y, 3 + 0.5 * y) + rng.normal(0, 0.05, 800)
    pts = np.c_[x, y, z]
    p = HeightsParams()
    one = fit_planes(pts, pixel_area_m2=0.1, params=p, seed=7)
    two = fit_planes(pts.copy(), pixel_area_m2=0.1, params=p, seed=7)
    assert [(q.a, q.b, q.c, q.inliers.tolist()) for q in one] == [
        (q.a, q.b, q.c, q.inliers.tolist()) for q in two
    ]
    assert len(one) == 2 and all(abs(q.slope_deg - 26.57) < 2 for q in one)
