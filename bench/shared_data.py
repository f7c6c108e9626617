"""Where the benches find the small real datasets (``../shared/data``, kept out of the repo).

The folder given on the command line wins, then ``$TWIN_SHARED_DATA``, then ``shared/data``
beside the checkout: the same order as the tests (``tests/conftest.py``), so a bench and the
test it backs read the same files wherever they are started from.
"""

from __future__ import annotations

import os
from pathlib import Path


def shared_data_dir(given: str | Path | None = None) -> Path:
    """The shared data folder: ``given``, else ``$TWIN_SHARED_DATA``, else beside the checkout."""
    if given:
        return Path(given)
    env = os.environ.get("TWIN_SHARED_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"
