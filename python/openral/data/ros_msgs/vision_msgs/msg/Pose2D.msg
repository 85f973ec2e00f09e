# A position and orientation in an image.
vision_msgs/Point2D position
# Radians.
float64 theta
