# OmDet-Turbo (Swin-T) zero-shot detector over a fixed, curated indoor vocabulary, run in
# process with transformers (the openral[hf] extra). The vocabulary is fixed by the labels file:
# SetDetectorQuery does not retarget this skill (that is the VLM sidecar's job).
schema_version: "0.1"
kind: detector
name: omdet-turbo-indoor
version: 1.0.0
description: >-
  OmDet-Turbo open-vocabulary detector over 266 indoor object classes (kitchenware, tableware,
  appliances, furniture, tools, containers, food); finds household objects COCO lacks, such as
  drawers, switches, jars and pans.
role: s1
runtime: pytorch
weights_uri: hf://omlab/omdet-turbo-swin-tiny-hf
license:
  spdx: Apache-2.0
  weights_license: Apache-2.0
  commercial_use: true
hardware:
  min_vram_gb: 2
  gpu_preferred: true
  cpu_ok: true
detector:
  engine: zeroshot_hf
  output_format: hf_zeroshot
  labels: indoor266.names
  input_size: [640, 640]
  score_threshold: 0.3
  nms_iou: 0.3
latency_budget_ms: 500
