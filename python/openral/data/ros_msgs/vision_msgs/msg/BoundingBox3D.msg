# A box in 3-D space: the pose of its centre and its extent along its own axes, in metres.
geometry_msgs/Pose center
geometry_msgs/Vector3 size
