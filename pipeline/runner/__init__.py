"""The staged runner: DAG of stages, dask execution, content-hash caching, the manifest."""

from pipeline.runner.run import RunOptions, RunResult, run_workflow

__all__ = ["RunOptions", "RunResult", "run_workflow"]
