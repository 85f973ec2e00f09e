# Invalid on purpose: unknown action field.
schema_version: '0.1'
kind: vla
name: corpus-vla
version: 0.1.0
description: A policy for the invalid-manifest corpus.
model_family: openvla
weights_uri: hf://example/policy-7b
license: {spdx: MIT, weights_license: MIT, commercial_use: true}
action: {action_space: ee_delta_6dof, dims: 7, chunk_size: 1, rate_hz: 5.0, gripper: true}
