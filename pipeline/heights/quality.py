"""Quality of building heights: flag codes, uncertainty, the run summary and its threshold."""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable

import numpy as np
import pandas as pd

from pipeline.errors import InputDataError
from pipeline.heights.params import HeightsParams

#: Flag code -> what it means. Codes marked (null) leave the building's heights null.
FLAG_CODES: dict[str, str] = {
    "invalid_geometry": "footprint was invalid and was repaired with make_valid",
    "not_polygonal": "footprint has no polygonal area (null)",
    "outside_raster": "footprint has no pixel inside the DSM/DTM window (null)",
    "low_coverage": "too few DSM cells with data inside the footprint (null)",
    "truncated_by_nodata": "part of the footprint has no DSM data (outside the raster or holes)",
    "roof_from_dsm": "too few roof points in the footprint: roof statistics from the DSM",
    "small_footprint": "footprint too small to erode; roof statistics use all its pixels",
    "ground_from_footprint": "no terrain around the building; ground from the DTM under it",
    "no_ground": "no DTM data around or under the building (null)",
    "ground_mostly_interpolated": "more than half of the ground cells are interpolated",
    "ground_offset": "DSM and DTM disagree on open ground (vertical datums or DTM error?)",
    "negative_height": "roof below the ground: the DTM is above the DSM here (null height)",
    "low_height": "height is low for a building",
    "possible_vegetation": "roof points fit no plane well (trees over or instead of a roof?)",
}


def flag(code: str, detail: str = "") -> dict[str, str]:
    """A flag ``{code, reason}``; ``detail`` (numbers) is appended to the generic reason."""
    reason = FLAG_CODES[code]
    return {"code": code, "reason": f"{reason}: {detail}" if detail else reason}


#: Weight of the roof's p90 - p50 spread in the roof term (calibrated, see the docstring).
SPREAD_FACTOR = 0.10
#: Weight of the terrain range around the building in the ground term (calibrated).
TERRAIN_FACTOR = 0.10


def height_uncertainty_m(
    *,
    height_spread: np.ndarray,
    roof_count: np.ndarray,
    ground_mad_m: np.ndarray,
    ground_count: np.ndarray,
    ground_range_m: np.ndarray,
    interpolated_fraction: np.ndarray,
    valid_fraction: np.ndarray,
    from_footprint: np.ndarray,
    params: HeightsParams,
) -> np.ndarray:
    """1-sigma uncertainty (metres) of ``height``: roof and ground terms in quadrature.

    Roof: DSM noise plus a tenth of the p90-p50 spread (the choice of percentile matters on
    pitched or cluttered roofs), inflated by missing coverage. Ground: the ring's robust scatter
    over the square root of its cells, measured/interpolated DTM noise, and a tenth of the
    terrain range around the building (one ground level on a slope) plus the missing
    fraction times that range (truncated buildings); ground read under the footprint counts
    as fully interpolated.

    Definition: a 1-sigma value, i.e. about 68 % of buildings should have
    ``|height - truth| <= height_uncertainty_m``. The two weights (:data:`SPREAD_FACTOR`,
    :data:`TERRAIN_FACTOR`, one value 0.10) were calibrated on sample seeds 101 + 202 (76
    buildings: 74 % within 1 sigma, 95 % within 2 sigma) and checked on unseen seeds 303 + 404
    (66 buildings: 65 % / 91 %); the previous 0.25 covered 96 % within 1 sigma (too cautious).
    """
    spread = np.nan_to_num(height_spread, nan=0.0)
    n_roof = np.maximum(roof_count, 1)
    roof = np.hypot(params.dsm_noise_m * (1 + 1 / np.sqrt(n_roof)), SPREAD_FACTOR * spread)
    roof = roof / np.sqrt(np.clip(np.nan_to_num(valid_fraction, nan=0.0), 0.05, 1.0))
    f_int = np.where(from_footprint, 1.0, np.nan_to_num(interpolated_fraction, nan=0.0))
    dtm = np.hypot((1 - f_int) * params.dtm_noise_m, f_int * params.dtm_interpolated_noise_m)
    scatter = 1.4826 * np.nan_to_num(ground_mad_m, nan=0.0) / np.sqrt(np.maximum(ground_count, 1))
    g_range = np.nan_to_num(ground_range_m, nan=0.0)
    # One level on a slope: a tenth of the range; the unseen part of a truncated building
    # may sit anywhere in the range.
    unseen = 1.0 - np.clip(np.nan_to_num(valid_fraction, nan=0.0), 0.0, 1.0)
    slope = np.hypot(TERRAIN_FACTOR * g_range, unseen * g_range)
    ground = np.sqrt(dtm**2 + scatter**2 + slope**2)
    return np.hypot(roof, ground)


class UnmeasurableBuildingsError(InputDataError):
    """Too many buildings could not be measured (bad rasters, wrong CRS, wrong footprints)."""


def summarise(table: pd.DataFrame) -> dict[str, object]:
    """Counts for the run summary: buildings, measured, unmeasurable, per flag, per roof type."""
    flags: Counter[str] = Counter()
    for fl in table["flags"]:
        flags.update(f["code"] for f in fl)
    measured = int(table["height"].notna().sum())
    return {
        "buildings": len(table),
        "measured": measured,
        "unmeasurable": len(table) - measured,
        "flags": dict(sorted(flags.items())),
        "roof_types": {str(k): int(v) for k, v in table["roof_type"].value_counts().items()},
    }


def check_unmeasurable(
    table: pd.DataFrame, params: HeightsParams, *, source: str | None = None
) -> None:
    """Raise :class:`UnmeasurableBuildingsError` when too many heights are null.

    Call it once on the whole run's table (not per tile). ``source`` names the input files.
    """
    n = len(table)
    if n == 0:
        return
    null = table["height"].isna()
    frac = float(null.mean())
    if frac > params.max_unmeasurable_fraction:
        reasons: Counter[str] = Counter()
        for fl in table.loc[null, "flags"]:
            reasons.update(_null_codes(fl))
        top = ", ".join(f"{c} ({k})" for c, k in reasons.most_common(4)) or "unknown"
        raise UnmeasurableBuildingsError(
            f"{int(null.sum())} of {n} buildings ({frac:.0%}) have no height, more than "
            f"max_unmeasurable_fraction={params.max_unmeasurable_fraction:.0%}; most common "
            f"reasons: {top}. Check that footprints and rasters overlap, share a CRS and a "
            "vertical datum, and that the DTM is below the DSM.",
            path=source,
            field="stages.heights.max_unmeasurable_fraction",
        )


_NULL_CODES = {"not_polygonal", "outside_raster", "low_coverage", "no_ground", "negative_height"}


def _null_codes(flags: Iterable[dict[str, str]]) -> list[str]:
    return [f["code"] for f in flags if f["code"] in _NULL_CODES]
