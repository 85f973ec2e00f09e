# The bundled default detector: NanoDet-g, COCO 80 classes, 416x416, ONNX.
# Provenance and licences: ATTRIBUTION.md. Graph facts (measured): BGR input, per-channel
# (x - mean) / std, six outputs matched by shape (3 strides x {sigmoid scores, 4x11 DFL bins}).
schema_version: "0.1"
kind: detector
name: nanodet-coco
version: 1.0.0
description: >-
  NanoDet-g one-stage detector for the 80 COCO classes (people, vehicles, animals, cups,
  bottles, chairs, ...) at 416x416; fast on a CPU, the bundled default.
role: s1
runtime: onnx
weights_uri: nanodet-g-416-coco.onnx
license:
  spdx: Apache-2.0
  weights_license: Apache-2.0
  commercial_use: true
hardware:
  gpu_preferred: false
  cpu_ok: true
detector:
  engine: nanodet_onnx
  output_format: nanodet_dfl
  labels: coco80.names
  input_size: [416, 416]
  score_threshold: 0.35
  nms_iou: 0.5
preprocessing:
  color_order: BGR
  scale: 1.0
  mean: [103.53, 116.28, 123.675]
  std: [57.375, 57.12, 58.395]
  resize: stretch
# About 17 ms per frame on a 2-core CPU with onnxruntime; the budget leaves headroom.
latency_budget_ms: 50
# The GPU tier runs it in half precision (heads in fp32, channels-last): the same boxes as fp32
# on every photo (IoU >= 0.9989) and against the CPU tier on live frames (tests/test_gpu_live.py,
# H100, 2026-12-25). The CPU tier runs fp32.
fp16: true
