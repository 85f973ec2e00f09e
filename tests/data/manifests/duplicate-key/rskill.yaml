# Invalid on purpose: the same key twice.
schema_version: "0.1"
kind: detector
name: corpus-a
name: corpus-b
