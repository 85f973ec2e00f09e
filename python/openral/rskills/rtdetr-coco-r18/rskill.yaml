# RT-DETR R18 (COCO 80 classes) in the official deploy ONNX format. The weights are not
# bundled: see README.md for how to export rtdetr_r18vd_coco.onnx into this folder.
# No engine is named: runtime onnx + output_format rtdetr_deploy resolve to rtdetr_onnx.
schema_version: "0.1"
kind: detector
name: rtdetr-coco-r18
version: 1.0.0
description: >-
  RT-DETR R18 real-time transformer detector for the 80 COCO classes at 640x640; more accurate
  than NanoDet, best on a GPU. Needs its ONNX weights exported locally.
role: s1
runtime: onnx
weights_uri: rtdetr_r18vd_coco.onnx
license:
  spdx: Apache-2.0
  weights_license: Apache-2.0
  commercial_use: true
hardware:
  min_vram_gb: 1
  gpu_preferred: true
  cpu_ok: true
detector:
  output_format: rtdetr_deploy
  labels: coco80.names
  input_size: [640, 640]
  score_threshold: 0.5
  # Set prediction (top-300 queries): no NMS.
  nms_iou: null
preprocessing:
  color_order: RGB
  scale: 1/255
  mean: [0.0, 0.0, 0.0]
  std: [1.0, 1.0, 1.0]
  resize: stretch
latency_budget_ms: 100
