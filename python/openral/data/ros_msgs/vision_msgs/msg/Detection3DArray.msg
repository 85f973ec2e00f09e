# Every object found in one scene.
std_msgs/Header header
Detection3D[] detections
