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
# Pinned to one commit of the Hub repository: the sidecar runs the model's own Python code
# (sidecar.trust_remote_code), and a branch could be moved to other code. A commit is the full
# 40-hex id of the snapshot (the folder name under
# ~/.cache/huggingface/hub/models--nvidia--LocateAnything-3B/snapshots/). To move to a newer
# one, review its code, then: huggingface-cli download nvidia/LocateAnything-3B --revision <id>
weights_uri: hf://nvidia/LocateAnything-3B@c32291ca5e996f5a7a485845b4f57a233936bba0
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
  trust_remote_code: true
latency_budget_ms: 3000
