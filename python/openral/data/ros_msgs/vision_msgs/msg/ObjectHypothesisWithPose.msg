# A class hypothesis with the pose it implies.
ObjectHypothesis hypothesis
geometry_msgs/PoseWithCovariance pose
