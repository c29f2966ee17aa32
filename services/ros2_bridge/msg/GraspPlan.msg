# One plan of LeafGrasp's grasp service (shared/plan.py, CONTRACTS.md "Plan result"), as a ROS 2 message.
# Frames: header.frame_id is the gantry's left rectified camera (OpenCV: X right, Y down, Z forward, metres).
# Absent numbers are NaN, absent strings empty, an absent leaf -1.
std_msgs/Header header
string scene_id
string plan_id
string cycle_id
string plant_id
string status                   # ok | no_target | error
string reason
string error
string mode                     # hybrid | geometric | neural | static
string decided_by
string model_version
string vertical                 # pose | ground_plane | camera_axis
int32 leaf_id
bool has_grasp
float64[2] grasp_pixel          # (u, v) px in the left rectified image
geometry_msgs/Point grasp_point # camera frame, metres
geometry_msgs/Vector3 approach  # unit approach direction, camera frame
float64 leaf_axis_rad
float64 score
float64 score_geometric
float64 score_cnn
float64 cnn_confidence
float64 cnn_weight
LeafSummary[] leaves
int32[] pareto_front
GraspCandidate[] candidates
string[] timing_names           # the planner's timings, by stage
float64[] timing_ms
