# The documented nDSM-only rule (no graph): surveys without imagery (lidar without colour).
# building probability = clip((ndsm - min_height_m) / (2 * height_softness_m) + 0.5, 0, 1)
#                      * (1 - sigmoid((roughness - roughness_max_m) / (roughness_max_m / 4)))
# roughness = windowed median of |ndsm - 3x3 median| on the coarser of the working grid and
# this card's 0.25 m grid (pipeline/segmentation/fusion.py); then clean-up (SegmentParams).
name: ndsm-rule
version: 1.0.0
kind: rule
description: nDSM >= min height, locally planar (low roughness); no model.
channels:
- name: ndsm
  mean: 0.0
  std: 1.0
gsd_m: 0.25
window_px: 256
overlap_px: 0
classes: [background, building]
building_class: 1
output: probabilities
licence: MIT
provenance:
  data: none (a rule; thresholds chosen on synthetic training seeds 1000+)
