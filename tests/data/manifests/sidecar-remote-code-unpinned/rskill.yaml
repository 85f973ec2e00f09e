# Invalid on purpose: remote code runs only from a commit, not the default branch.
schema_version: '0.1'
kind: detector
name: corpus-vlm
version: 0.1.0
description: A grounding VLM for the invalid-manifest corpus.
role: s1
runtime: pytorch
weights_uri: hf://example/grounding-vlm
license: {spdx: Apache-2.0, weights_license: CC-BY-NC-4.0, commercial_use: false}
detector:
  engine: vlm_sidecar
  output_format: grounding_text
  input_size: [640, 480]
  scores: none
  default_query: [mug]
latency_budget_ms: 3000
sidecar: {quantization: nf4, trust_remote_code: true}
