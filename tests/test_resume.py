"""A run killed with SIGKILL at any point, then started again, ends identical to a clean run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from artifacts import artefact_sums
from survey_factory import make_survey

from pipeline.manifest import Manifest

TWIN = [sys.executable, "-m", "pipeline.cli"]
#: Fixed creation time for the twin index (reproducible builds), so runs compare byte for byte.
ENV = {**os.environ, "SOURCE_DATE_EPOCH": "1700000000"}


def _start(wf: Path, out: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [*TWIN, "run", str(wf), "--out", str(out), "--workers", "2", "--log-level", "WARNING"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
        env=ENV,
    )


def _kill_when(proc: subprocess.Popen, ready: Callable[[], bool], timeout: float = 120) -> bool:
    """SIGKILL the run's whole process group (runner and dask workers) once ``ready()``."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if proc.poll() is not None:
            return False  # finished before the kill point
        if ready():
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            return True
        time.sleep(0.01)
    raise AssertionError("kill point never reached")


def _records(out: Path, stage: str) -> int:
    d = out / ".cache" / stage
    return len(list(d.glob("*.json"))) if d.is_dir() else 0


def _writing_cog(out: Path) -> bool:
    d = out / "rasters"
    return d.is_dir() and any(".tmp-" in p.name for p in d.iterdir())


@pytest.mark.slow
def test_sigkill_at_any_point_then_resume_gives_identical_outputs(tmp_path: Path) -> None:
    wf = make_survey(
        tmp_path / "s", width=720, height=640, res=0.5, chunk_size_px=96, tile_size_m=60.0
    )
    ref = tmp_path / "ref"
    assert (
        subprocess.run(
            [*TWIN, "run", str(wf), "--out", str(ref), "--workers", "2"],
            capture_output=True,
            env=ENV,
        ).returncode
        == 0
    )
    expected = artefact_sums(ref)
    assert len(expected) > 4 * 56  # 56 chunks x 4 layers, 4 COGs, tiles.json

    out = tmp_path / "killed"
    kill_points = [
        lambda: (out / "manifest.json").exists(),  # during start-up
        lambda: _records(out, "ingest") >= 5,  # a few chunks in
        lambda: _records(out, "ingest") >= 30,  # mid-stage
        lambda: _writing_cog(out),  # while a COG is half-written
    ]
    killed = 0
    for ready in kill_points:
        proc = _start(wf, out)
        killed += _kill_when(proc, ready)
    assert killed >= 3, "the run finished before most kill points; make the survey larger"

    final = subprocess.run(
        [*TWIN, "run", str(wf), "--out", str(out), "--workers", "2"],
        capture_output=True,
        text=True,
        env=ENV,
    )
    assert final.returncode == 0, final.stderr
    assert artefact_sums(out) == expected
    # Work finished before the kills was not redone.
    again = subprocess.run(
        [*TWIN, "run", str(wf), "--out", str(out), "--workers", "1"],
        capture_output=True,
        text=True,
        env=ENV,
    )
    assert again.returncode == 0
    m = Manifest.read(out)
    assert all(s.tasks_executed == 0 and s.tasks_cached == s.tasks_total for s in m.stages)
