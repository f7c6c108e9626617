"""Constants shared across the package."""

from __future__ import annotations

#: Metres per unit for the vertical units we accept.
METRES_PER_UNIT: dict[str, float] = {
    "metre": 1.0,
    "foot": 0.3048,
    "us_survey_foot": 1200.0 / 3937.0,
}

#: Nodata value of every float32 elevation raster we write.
ELEVATION_NODATA: float = -9999.0

#: Elevations (metres) outside this range are implausible on Earth's land surface.
PLAUSIBLE_ELEVATION_M: tuple[float, float] = (-500.0, 9000.0)

#: Folder (under OUT) for intermediate per-task files, and the cache records.
WORK_DIR = "work"
CACHE_DIR = ".cache"
