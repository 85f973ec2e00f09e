# What a whole image (or region) shows, without a box.
std_msgs/Header header
ObjectHypothesis[] results
