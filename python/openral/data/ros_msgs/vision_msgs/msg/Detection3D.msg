# One object found in 3-D: its class hypotheses and its box.
std_msgs/Header header
ObjectHypothesisWithPose[] results
BoundingBox3D bbox
string id
