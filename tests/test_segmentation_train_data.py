"""The training and calibration commands' seed lists."""

from __future__ import annotations

from pipeline.segmentation.train.data import parse_seeds


def test_seed_lists_take_inclusive_ranges_and_single_seeds() -> None:
    # the bundled model's card: train 1000-1039, validate 1900-1901
    assert parse_seeds("1000-1039") == list(range(1000, 1040))
    assert parse_seeds("1000-1002,1900,1905-1906") == [1000, 1001, 1002, 1900, 1905, 1906]
    assert parse_seeds("7") == [7]
