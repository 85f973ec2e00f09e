# NVIDIA LocateAnything-3B, an open-vocabulary grounding VLM, run in its own pinned venv (the
# VLM sidecar, reached over ZMQ + msgpack) and loaded with 4-bit NF4 weights.
# NON-COMMERCIAL weights: the palette offers this skill only when non-commercial use is allowed.
# The model emits boxes without scores: detections carry confidence 1.0, no threshold applies.
schema_version: "0.1"
kind: detector
name: locateanything-3b-nf4
version: 1.0.0
description: >-
  LocateAnything-3B grounding VLM: finds whatever the current text query names (any object,
  part or description); retarget it with SetDetectorQuery. Slow (seconds per frame), GPU only,
  research use only.
role: s1
runtime: pytorch
weights_uri: hf://nvidia/LocateAnything-3B
license:
  spdx: Apache-2.0
  weights_license: LicenseRef-NVIDIA-Non-Commercial
  commercial_use: false
hardware:
  min_vram_gb: 4
  gpu_preferred: true
  cpu_ok: false
detector:
  engine: vlm_sidecar
  output_format: grounding_text
  # Frames are sent to the sidecar at this size.
  input_size: [640, 480]
  scores: none
  default_query: [mug, bread, drawer handle, light switch]
sidecar:
  quantization: nf4
  timeout_s: 30
latency_budget_ms: 3000
