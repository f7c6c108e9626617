"""Type aliases shared across the package."""

from __future__ import annotations

from typing import Literal, TypeAlias

BBox: TypeAlias = tuple[float, float, float, float]
"""(left, bottom, right, top) in the CRS of the object that carries it."""

RasterRole: TypeAlias = Literal["orthophoto", "nir", "dsm", "dtm"]
VerticalUnit: TypeAlias = Literal["metre", "foot", "us_survey_foot"]
