# Invalid on purpose: ros_action needs action_server.
schema_version: '0.1'
kind: ros_action
name: corpus-ros
version: 0.1.0
description: An action-server skill for the invalid-manifest corpus.
action_type: my_pkg/action/Pick
license: {spdx: Apache-2.0, commercial_use: true}
