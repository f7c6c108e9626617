name: building-rgbn-unet8
version: 1.2.0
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
  epochs: 16
  patches_per_epoch: 640
  validation_metrics:
    pixel_iou: 0.9657
  script: python -m pipeline.segmentation.train --name building-rgbn-unet8 --version
    1.2.0 --channels red,green,blue,ndsm --gsd-m 0.25 --width 8 --train-seeds 1000-1039
    --val-seeds 1900-1901 --extent-m 200 --epochs 16 --patches 640 --patch-px 192
    --batch 8 --lr 3e-3 --edge-weight 2 --wall-weight 8 --seed 0 --cache /tmp/twin-train-cache
  patch_px: 192
  batch: 8
  lr: 0.003
  edge_weight: 2.0
  wall_weight: 8.0
  width: 8
  torch_version: 2.13.0+cpu
  train_wall_s: 269
  val_pixel_iou_per_epoch:
  - 0.1263
  - 0.8477
  - 0.9486
  - 0.9505
  - 0.9606
  - 0.9596
  - 0.9626
  - 0.962
  - 0.9646
  - 0.954
  - 0.9648
  - 0.9656
  - 0.9649
  - 0.965
  - 0.9656
  - 0.9657
