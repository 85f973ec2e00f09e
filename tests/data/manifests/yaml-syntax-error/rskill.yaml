# Invalid on purpose: broken YAML (unclosed flow sequence).
schema_version: "0.1"
kind: detector
name: corpus-yaml
detector:
  input_size: [416, 416
  labels: [cup]
