"""Parameters of building segmentation (pydantic v2, ``extra="forbid"``, units in the names)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class SegmentParams(BaseModel):
    """How the model probability becomes building footprints.

    Lengths are metres and areas square metres in the working CRS.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    # --- inference ---
    batch_windows: int = Field(8, ge=1, description="Model windows per onnxruntime call.")
    fallback_model: str | None = Field(
        "ndsm-rule",
        description="Model or rule used when the survey lacks a channel of the model; None=fail.",
    )
    # --- fusion (see docs/segmentation.md) ---
    fusion: Literal["fused", "model", "rule"] = Field(
        "fused", description="fused: model x physical gates; model: model only; rule: gates only."
    )
    min_height_m: float = Field(2.0, description="nDSM gate centre: buildings stand this tall.")
    height_softness_m: float = Field(0.3, gt=0.0, description="Width of the nDSM sigmoid gate.")
    exg_max: float | None = Field(
        0.33, description="Excess-green gate centre (vegetation above it); None = no gate."
    )
    exg_softness: float = Field(0.03, gt=0.0)
    exg_in_fused: bool = Field(
        False,
        description="Apply the excess-green gate to the model too (always used by the rule); "
        "off: the model sees the colours, and the gate removed green roofs.",
    )
    ndvi_max: float | None = Field(
        0.1,
        description="NDVI gate centre, with a near-infrared image: vegetation above it "
        "(0.1: the upper end of non-vegetated surfaces); None = no gate.",
    )
    ndvi_softness: float = Field(0.025, gt=0.0)
    ndvi_in_fused: bool = Field(
        True,
        description="Apply the NDVI gate to the model too (always used by the rule): the RGB "
        "model calls real tree crowns buildings, and NIR separates them (docs/segmentation.md).",
    )
    multi_return_max: float | None = Field(
        0.3,
        description="Lidar gate centre: share of a cell's pulses split into several returns "
        "(window median), vegetation above it; roofs <= 0.1. Point-cloud surveys only; "
        "None = no gate.",
    )
    multi_return_softness: float = Field(0.05, gt=0.0)
    multi_return_window_m: float = Field(
        2.5, gt=0.0, description="Side of the median window of the multi-return gate, metres."
    )
    multi_return_in_fused: bool = Field(
        True, description="Apply the multi-return gate to the model too (always used by the rule)."
    )
    planar_seed_max_m: float | None = Field(
        0.05,
        description="Planar-roof test, lidar surveys (the plane_residual layer): a cell whose "
        "first returns fit a plane to this RMS, metres, is a roof seed; building instances "
        "with too few seeds (planar_min_share) are dropped (dense tree crowns). None = no test.",
    )
    planar_min_share: float = Field(
        0.02,
        ge=0.0,
        le=1.0,
        description="Smallest share of roof seeds among an instance's cells with a residual.",
    )
    planar_in_fused: bool = Field(
        True, description="Apply the planar-roof test to the model's instances too."
    )
    roughness_max_m: float | None = Field(
        0.15, description="Roughness gate centre (windowed median), metres; None = no gate."
    )
    roughness_window_m: float = Field(
        2.25, gt=0.0, description="Side of the median window of the roughness gate."
    )
    roughness_in_fused: bool = Field(
        True,
        description="Apply the roughness gate to the model too (always used by the rule): the "
        "RGB model calls real tree crowns buildings (docs/segmentation.md, Real data).",
    )
    threshold: float = Field(0.5, gt=0.0, lt=1.0, description="Building if fused prob >= this.")
    # --- clean-up ---
    open_radius_m: float = Field(0.3, ge=0.0, description="Morphological opening radius.")
    min_area_m2: float = Field(15.0, ge=0.0, description="Drop buildings/parts below this.")
    max_hole_m2: float = Field(
        10.0, ge=0.0, description="Fill holes below this; larger ones are courtyards and stay."
    )
    # --- instances ---
    split_on_edges: bool = Field(True, description="Separate touching buildings on the edge class.")
    interior_threshold: float = Field(
        0.7, gt=0.0, lt=1.0, description="Seeds: interior-class probability >= this."
    )
    merge_colour_max: float | None = Field(
        None,
        description="Re-merge touching split parts whose mean RGB differ less (0-255); None=off.",
    )
    merge_chroma_max: float | None = Field(
        0.02,
        description="Re-merge touching split parts whose sunlit mean chromaticity differ less "
        "(0..1; the same roof material); None = off.",
    )
    merge_pitch_slope: float | None = Field(
        0.25,
        description="Re-merge by material only parts of one roof form: pitched (lower "
        "quartile of the interior nDSM slope >= this, m/m) or flat; None = any form.",
    )
    merge_tilt_max: float | None = Field(
        0.1,
        description="With merge_pitch_slope: two flat (not pitched) parts re-merge only if "
        "their tilts (per-axis medians of the interior nDSM gradient, m/m) differ by less "
        "than this: a shed against a flat level is another building (0.1 chosen on "
        "validation seeds 501-505); None = off.",
    )
    merge_shadow_ratio: float | None = Field(
        0.55,
        description="With merge_pitch_slope: of two touching flat parts, the darker one lies in "
        "the other's cast shadow when its 90th-percentile brightness is below this share "
        "(0..1) of the other's and its mean nDSM height is lower; its chromaticity is then "
        "compared after removing the survey's shadow tint (estimated from shadowed and sunlit "
        "pixels of its flat roofs; 0.55 chosen on validation seeds 501-505); None = off.",
    )
    merge_ridge_cos: float | None = Field(
        -0.7,
        description="With merge_pitch_slope and merge_tilt_max: two touching pitched parts, "
        "each a single plane (tilt >= merge_pitch_slope), whose uphill tilts are opposite "
        "(cosine <= this), that rise toward each other and meet without an nDSM step "
        "(split_step_m) are the planes of one gable or hip and re-merge whatever their "
        "colours (the shaded plane is lit by the sky alone); None = off.",
    )
    merge_parapet_m: float | None = Field(
        0.25,
        description="With merge_pitch_slope: two touching flat parts whose roofs lie "
        "merge_parapet_step_m or more apart do not re-merge by material when either is ringed "
        "by a parapet this tall (median height, m, above its roof plane of the second model "
        "pixel in from its outline against open ground): a parapet marks the edge of a whole "
        "roof (0.25 chosen on the cross-check's seeds 901-905, 1101-1105); None = off.",
    )
    merge_parapet_step_m: float = Field(
        1.5,
        gt=0.0,
        description="Height difference (m) of two flat parts' roofs from which merge_parapet_m "
        "applies: smaller steps split one roof over noise or sloping ground (chosen with it).",
    )
    merge_pitched_step_m: float | None = Field(
        2.5,
        gt=0,
        description="With merge_pitch_slope: two touching pitched parts whose roofs step by "
        "this much (m) across their shared edge (median nDSM of each part 2 model pixels from "
        "it) do not re-merge by material: one pitched roof is continuous, so a wall between "
        "two roofs of one material parts two buildings (2.5 chosen on the cross-check's seeds "
        "901-905, 1101-1105: 156 merges within one roof at most 1.85, the wrong ones 1.23, "
        "3.07 and 3.53); None = off.",
    )
    merge_wrapped_share: float | None = Field(
        0.7,
        description="After the material re-merge, a part merges with the neighbour holding at "
        "least this share (0..1) of its outline: wrapped on three sides, it is a structure on "
        "that roof or a wing of it, not another building; None = off.",
    )
    split_chroma_step: float | None = Field(
        0.05,
        description="With imagery, also cut instances where the roof chromaticity (3x3 range, "
        "0..1) changes by more than this (a neighbour of another material); None = off.",
    )
    split_step_m: float | None = Field(
        0.5,
        description="Also split where the nDSM steps by more than this (parts of one roof are "
        "re-merged by material); None = off.",
    )
    split_step_rule_m: float | None = Field(
        None, description="Step split of the nDSM rule (it has no edge class); None = off."
    )
    # --- vectorise ---
    simplify_m: float = Field(0.2, ge=0.0, description="Douglas-Peucker tolerance.")
    regularise: bool = True
    regularise_tolerance_m: float = Field(
        0.5, ge=0.0, description="A regularised outline moves no edge farther than this."
    )
    right_angle_tolerance_deg: float = Field(
        15.0, ge=0.0, le=45.0, description="Edges this close to the dominant axes are snapped."
    )
    id_grid_m: float = Field(1.0, gt=0.0, description="Rounding of the point that seeds the id.")

    def planar_test_on(self, *, rule: bool) -> bool:
        """Whether the planar-roof test runs (on surveys with a ``plane_residual`` layer):
        ``rule`` is True for the nDSM rule (a rule card or ``fusion: rule``)."""
        return (
            self.planar_seed_max_m is not None
            and self.fusion != "model"
            and (rule or self.planar_in_fused)
        )
