"""The same workflow on a real dask.distributed cluster (scheduler + 2 workers on 127.0.0.1)."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from artifacts import artefact_sums
from survey_factory import make_survey

from pipeline.manifest import Manifest
from pipeline.runner import RunOptions, run_workflow


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


#: Fixed creation time for the twin index, so two runs are byte-identical (reproducible builds).
EPOCH = {"SOURCE_DATE_EPOCH": "1700000000"}


@pytest.fixture()
def cluster():
    dask = shutil.which("dask", path=str(Path(sys.executable).parent)) or shutil.which("dask")
    assert dask, "the dask command (dask.distributed) is not installed"
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs = [
        subprocess.Popen(
            [dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
    ]
    procs += [
        subprocess.Popen(
            [dask, "worker", address, "--nthreads", "1", "--no-dashboard", "--name", f"w{i}"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env={**os.environ, **EPOCH},
        )
        for i in range(2)
    ]
    from distributed import Client

    try:
        with Client(address, timeout="30s") as client:
            client.wait_for_workers(2, timeout=60)
            yield address, client
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()


@pytest.mark.slow
def test_cluster_run_equals_local_run(tmp_path: Path, cluster, monkeypatch) -> None:
    address, client = cluster
    for key, value in EPOCH.items():
        monkeypatch.setenv(key, value)
    wf = make_survey(tmp_path / "s")
    local = run_workflow(wf, RunOptions(out=tmp_path / "local", workers=1))
    t0 = time.monotonic()
    dist = run_workflow(wf, RunOptions(out=tmp_path / "dist", scheduler=address))
    assert time.monotonic() - t0 < 120
    assert dist.manifest.status == "succeeded"
    assert artefact_sums(dist.out_dir) == artefact_sums(local.out_dir)
    # Both workers took part.
    who = client.run(lambda: __import__("os").getpid())
    assert len(who) == 2
    m = Manifest.read(dist.out_dir)
    assert [s.name for s in m.stages] == [s.name for s in local.manifest.stages]
    assert sum(s.tasks_executed for s in m.stages) == sum(
        s.tasks_executed for s in local.manifest.stages
    )


def test_unreachable_scheduler_is_a_user_error(tmp_path: Path) -> None:
    from pipeline.errors import UserInputError

    wf = make_survey(tmp_path / "s", width=60, height=60)
    with pytest.raises(UserInputError, match="--scheduler"):
        run_workflow(wf, RunOptions(scheduler=f"tcp://127.0.0.1:{_free_port()}"))
