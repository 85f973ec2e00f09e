# Boxes found in one scene.
std_msgs/Header header
vision_msgs/BoundingBox3D[] boxes
