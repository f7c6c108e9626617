#!/usr/bin/env bash
# Train the bundled segmentation model(s) into pipeline/models/ (make train-model).
# Needs the train extra: pip install torch==2.13.0 (plus onnx for the export).
# Reproducible: sample seeds, patch/torch seed and epochs are fixed here and recorded in the card.
# Training seeds are 1000+ and validation seeds 1900+; evaluation seeds 1-5 are never used.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
CACHE=${TWIN_TRAIN_CACHE:-/tmp/twin-train-cache}
# 1.2.0: 16 epochs of 640 patches (4x the training of 1.1.0; docs/segmentation.md, "Bundled models")
"$PY" -m pipeline.segmentation.train --name building-rgbn-unet8 --version 1.2.0 \
  --channels red,green,blue,ndsm --gsd-m 0.25 --width 8 \
  --train-seeds 1000-1039 --val-seeds 1900-1901 --extent-m 200 \
  --epochs 16 --patches 640 --patch-px 192 --batch 8 --lr 3e-3 --edge-weight 2 --wall-weight 8 --seed 0 --cache "$CACHE"
# static int8 (QDQ) variant, calibrated on training seeds only
"$PY" -m pipeline.segmentation.train.quantise building-rgbn-unet8 \
  pipeline/models/building-rgbn-unet8-int8.onnx --seeds 1000-1003 --cache "$CACHE"
# the same U-Net at 0.35 m, opt-in (`model: building-rgbn-unet8-35cm`): ~1.35x the stage's
# throughput for more segmentation splits and cross-check errors
# (docs/segmentation.md, "Model GSD")
"$PY" -m pipeline.segmentation.train --name building-rgbn-unet8-35cm --version 1.0.0 \
  --channels red,green,blue,ndsm --gsd-m 0.35 --width 8 \
  --train-seeds 1000-1039 --val-seeds 1900-1901 --extent-m 200 \
  --epochs 8 --patches 320 --patch-px 192 --batch 8 --lr 3e-3 --edge-weight 2 --wall-weight 8 --seed 0 --cache "$CACHE"
# nDSM-only variant for surveys without imagery (opt-in with `model: building-ndsm-unet8`;
# the default fallback stays the nDSM rule, which does better on the real lidar survey)
"$PY" -m pipeline.segmentation.train --name building-ndsm-unet8 --version 1.0.0 \
  --channels ndsm,dsm_slope,ndsm_rough --gsd-m 0.25 --width 8 \
  --train-seeds 1000-1039 --val-seeds 1900-1901 --extent-m 200 \
  --epochs 8 --patches 320 --patch-px 192 --batch 8 --lr 3e-3 --edge-weight 2 --wall-weight 8 --seed 0 --threads 1 --cache "$CACHE"
