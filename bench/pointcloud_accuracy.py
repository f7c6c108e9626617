"""Accuracy of point-cloud rasters against real references (Montpellier IGN, Delft BGT).

Usage: python bench/pointcloud_accuracy.py [DATA_DIR]   (default ../shared/data)
Prints the numbers of docs/pointcloud.md; exits 1 when a target of issue 3 is missed.
"""

from __future__ import annotations

import sys
from pathlib import Path

from pipeline.datasets import default_data_dir
from pipeline.pointcloud.accuracy import delft_accuracy, montpellier_accuracy


def main(argv: list[str]) -> int:
    root = Path(argv[1]) if len(argv) > 1 else default_data_dir(Path(__file__).resolve().parents[1])
    ok = True
    for name, result in montpellier_accuracy(root / "montpellier").items():
        print(f"montpellier {name}: {result}")
        ok &= result.get("pass", True)
    for name, result in delft_accuracy(root / "delft").items():
        print(f"delft {name}: {result}")
        ok &= result.get("pass", True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv))
