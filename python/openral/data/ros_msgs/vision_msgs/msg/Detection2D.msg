# One object found in an image: its class hypotheses and its box.
std_msgs/Header header
ObjectHypothesisWithPose[] results
BoundingBox2D bbox
# A tracker's id for the object, if any.
string id
