# Invalid on purpose: action_type is pkg/action/Name.
schema_version: '0.1'
kind: ros_action
name: corpus-ros
version: 0.1.0
description: An action-server skill for the invalid-manifest corpus.
action_server: /arm/pick
action_type: Pick
license: {spdx: Apache-2.0, commercial_use: true}
