# One detected object in a camera frame (openral.schemas.ObjectDetection2D).
# The box is axis-aligned, in pixels of the source frame; origin top-left, y pointing down.

# Class name.
string label
# Index of the label in the detector's label list (or its current query).
int32 class_id
# Score in 0..1 (1.0 from models that emit no scores).
float32 confidence
# Left edge, top edge, width and height of the box, in pixels.
float32 x
float32 y
float32 width
float32 height
