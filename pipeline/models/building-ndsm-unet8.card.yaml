name: building-ndsm-unet8
version: 1.0.0
kind: onnx
description: U-Net (width 8) building segmentation from ndsm, dsm_slope, ndsm_rough.
channels:
- name: ndsm
  mean: 2.0
  std: 5.0
- name: dsm_slope
  mean: 15.0
  std: 20.0
- name: ndsm_rough
  mean: 0.05
  std: 0.1
gsd_m: 0.25
window_px: 256
overlap_px: 32
classes:
- background
- building
- building_edge
building_class: 1
edge_class: 2
output: logits
input_name: input
licence: MIT (weights trained by twin-pipeline on synthetic data)
provenance:
  data: pipeline.sample.generate_sample surveys, 200 m at 0.1 m GSD, resampled to
    0.25 m
  train_seeds:
  - 1000
  - 1001
  - 1002
  - 1003
  - 1004
  - 1005
  - 1006
  - 1007
  - 1008
  - 1009
  - 1010
  - 1011
  - 1012
  - 1013
  - 1014
  - 1015
  - 1016
  - 1017
  - 1018
  - 1019
  - 1020
  - 1021
  - 1022
  - 1023
  - 1024
  - 1025
  - 1026
  - 1027
  - 1028
  - 1029
  - 1030
  - 1031
  - 1032
  - 1033
  - 1034
  - 1035
  - 1036
  - 1037
  - 1038
  - 1039
  validation_seeds:
  - 1900
  - 1901
  torch_seed: 0
  epochs: 8
  patches_per_epoch: 320
  validation_metrics:
    pixel_iou: 0.9855
  script: python -m pipeline.segmentation.train --name building-ndsm-unet8 --version
    1.0.0 --channels ndsm,dsm_slope,ndsm_rough --gsd-m 0.25 --width 8 --train-seeds
    1000-1039 --val-seeds 1900-1901 --extent-m 200 --epochs 8 --patches 320 --patch-px
    192 --batch 8 --lr 3e-3 --edge-weight 2 --wall-weight 8 --seed 0 --threads 1 --cache
    /tmp/twin-train-cache --out /tmp/ndsm-model
  patch_px: 192
  batch: 8
  lr: 0.003
  edge_weight: 2.0
  wall_weight: 8.0
  width: 8
  torch_version: 2.13.0+cpu
  train_wall_s: 1192
  val_pixel_iou_per_epoch:
  - 0.1178
  - 0.1658
  - 0.9268
  - 0.9475
  - 0.9831
  - 0.9789
  - 0.9815
  - 0.9855
  note: 'trained with --out /tmp/ndsm-model on a shared 2-core machine, then copied
    to pipeline/models; not the default fallback (ndsm-rule is): it loses to the rule
    on Delft lidar'
  test_metrics_seeds_1_5_no_imagery:
    pixel_iou: 0.9786
    object_f1: 0.8534
    precision: 0.7828
    recall: 0.9383
    boundary_median_m: 0.066
  real_data:
    delft_vs_class6:
      pixel_iou: 0.765
      object_f1: 0.074
    delft_vs_bgt:
      pixel_iou: 0.694
      object_f1: 0.139
    montpellier_vs_class6:
      pixel_iou: 0.797
      object_f1: 0.143
    ndsm_rule_for_comparison:
      delft_vs_class6_f1: 0.459
      delft_vs_class6_iou: 0.791
      delft_vs_bgt_f1: 0.045
      montpellier_iou: 0.505
