# Invalid on purpose: a relative weights path stays inside the skill folder.
schema_version: '0.1'
kind: detector
name: corpus-detector
version: 0.1.0
description: An ONNX detector for the invalid-manifest corpus.
role: s1
runtime: onnx
weights_uri: ../model.onnx
license: {spdx: Apache-2.0, weights_license: Apache-2.0, commercial_use: true}
detector:
  engine: nanodet_onnx
  output_format: nanodet_dfl
  labels: [cup, person]
  input_size: [416, 416]
  score_threshold: 0.35
preprocessing:
  color_order: BGR
  scale: 1.0
  mean: [0.0, 0.0, 0.0]
  std: [1.0, 1.0, 1.0]
  resize: stretch
latency_budget_ms: 50
