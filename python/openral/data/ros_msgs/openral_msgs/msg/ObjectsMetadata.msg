# All detections of one frame from one detector (openral.schemas.ObjectsMetadata),
# published on /openral/perception/objects.

# stamp: capture time of the frame; frame_id: coordinate frame of the camera.
std_msgs/Header header
# Which camera/source the frame came from.
string sensor_id
# Which detector produced it (the rSkill name).
string model_id
# The detections, possibly none.
ObjectDetection2D[] detections
