# Invalid on purpose: a tab in the indentation.
schema_version: "0.1"
kind: detector
license:
	spdx: MIT
