# One grasp point candidate of a LeafGrasp plan; rejected is empty when pre-grasp validation accepted it.
int32 u                         # px, column of the left rectified image
int32 v                         # px, row
float64 geometric
float64 cnn                     # NaN when the CNN did not score it
float64 confidence              # NaN when absent
float64 weight
float64 score
string rejected
