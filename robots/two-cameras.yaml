# A robot with two cameras, for `openral run --config robots/two-cameras.yaml` and
# `openral doctor --config robots/two-cameras.yaml`. Both cameras are test patterns here so
# the file runs anywhere; a real robot names its cameras' sources, e.g.
#   source: rtsp://192.168.1.20/stream1     (an IP camera)
#   source: /dev/video2                     (a V4L2 camera; or v4l2:/dev/video2)
#   source: recordings/run.mcap#/head/image (a recorded topic)
schema_version: "0.1"
name: two-cameras
default_camera: head           # the camera skills run on (the first one unless named)
cameras:
  - sensor_id: head
    source: test:640x480@30    # what `openral run --source` takes
    memory: system             # what its tee carries: system, or cuda
    # policy_format: NV12      # its policy leg's frames (RGB unless given)
    # policy_memory: cuda      # with memory cuda: the policy leg hands over the device frame
    # wait: spin               # its detectors wait for frames spinning (near: just before each)
    frame_id: head_camera_optical
  - sensor_id: wrist
    source: test:320x240@30
    width: 160                 # observations scaled to this size in their branch
    height: 120
    fps: 30                    # at most this many observations a second
    frame_id: wrist_camera_optical
    # calibration: wrist.yaml  # a camera_calibration YAML, relative to this file
