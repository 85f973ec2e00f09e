# A point in an image, in pixels.
float64 x
float64 y
