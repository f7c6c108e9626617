name: building-rgbn-unet8-35cm
version: 1.0.0
kind: onnx
description: U-Net (width 8) building segmentation from red, green, blue, ndsm.
channels:
- name: red
  mean: 128.0
  std: 64.0
- name: green
  mean: 128.0
  std: 64.0
- name: blue
  mean: 128.0
  std: 64.0
- name: ndsm
  mean: 2.0
  std: 5.0
gsd_m: 0.35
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
    0.35 m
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
    pixel_iou: 0.9506
  script: python -m pipeline.segmentation.train --name building-rgbn-unet8-35cm --version
    1.0.0 --channels red,green,blue,ndsm --gsd-m 0.35 --width 8 --train-seeds 1000-1039
    --val-seeds 1900-1901 --extent-m 200 --epochs 8 --patches 320 --patch-px 192 --batch
    8 --lr 3e-3 --edge-weight 2 --wall-weight 8 --seed 0 --cache /tmp/twin-train-cache
  patch_px: 192
  batch: 8
  lr: 0.003
  edge_weight: 2.0
  wall_weight: 8.0
  width: 8
  torch_version: 2.13.0+cpu
  train_wall_s: 199
  val_pixel_iou_per_epoch:
  - 0.2367
  - 0.768
  - 0.8853
  - 0.9538
  - 0.9568
  - 0.9497
  - 0.9499
  - 0.9506
