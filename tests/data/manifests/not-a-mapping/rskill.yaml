# Invalid on purpose: a list, not a mapping.
- kind: detector
- name: corpus
