# The documented nDSM-only rule (no graph): surveys without imagery (lidar without colour).
# building probability = sigmoid((ndsm - min_height_m) / height_softness_m)
#                      * (1 - sigmoid((roughness - roughness_max_m) / (roughness_max_m / 4)))
# computed on a 0.25 m grid, then clean-up and nDSM-step splitting (SegmentParams).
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
