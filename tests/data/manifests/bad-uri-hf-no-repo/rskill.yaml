# Invalid on purpose: hf:// needs org/repo.
schema_version: '0.1'
kind: detector
name: corpus-zeroshot
version: 0.1.0
description: A zero-shot detector for the invalid-manifest corpus.
role: s1
runtime: pytorch
weights_uri: hf://omlab
license: {spdx: Apache-2.0, weights_license: Apache-2.0, commercial_use: true}
detector:
  output_format: hf_zeroshot
  labels: [mug, jar]
  input_size: [640, 640]
  score_threshold: 0.3
latency_budget_ms: 500
