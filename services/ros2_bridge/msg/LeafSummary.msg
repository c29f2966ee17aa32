# One ranked leaf of a LeafGrasp grasp plan (camera frame, metres).
int32 id
float64 score
geometry_msgs/Point centroid
float64 area_cm2
int32 pixels
bool touches_border
float64 clutter
float64 distance
float64 visibility
