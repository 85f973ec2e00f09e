# An axis-aligned (theta = 0) or rotated box in an image: its centre and its size, in pixels.
vision_msgs/Pose2D center
float64 size_x
float64 size_y
