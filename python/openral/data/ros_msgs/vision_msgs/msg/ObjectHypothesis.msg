# One class an object may be, and how sure the detector is.
string class_id
float64 score
