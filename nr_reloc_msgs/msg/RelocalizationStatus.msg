# State of the nr_reloc relocalization node, published on ~/status.
uint8 IDLE=0
uint8 RELOCALIZING=1
uint8 LOCALIZED=2
uint8 FAILED=3

std_msgs/Header header
uint8 state
# Reason for the current state (e.g. the last failure cause).
string message
# Last accepted pose (map frame); valid when has_pose is true.
bool has_pose
geometry_msgs/PoseWithCovarianceStamped last_pose
# The map last_pose is in (its header.frame_id is that map's frame); empty without a pose.
string map_id
# 1-sigma position (m) and rotation (deg) of last_pose's covariance along its worst direction.
float32 last_pose_position_sigma_m
float32 last_pose_rotation_sigma_deg
uint32 inlier_count
uint32 outlier_count
# Fraction of the frame's valid points that agree with the map after refinement, 0..1.
float32 fitness
# Processing latency of the last processed frame: its receipt by the node to the publication of
# its result, steady clock, milliseconds.
float32 latency_ms
# Frames received, processed, dropped (stale or skipped) and rejected (bad input) since start.
uint64 frames_received
uint64 frames_processed
uint64 frames_dropped
uint64 frames_rejected
# Rejected frames by reason, parallel arrays.
string[] reject_reasons
uint64[] reject_counts
# TF of accepted poses: the mode in effect (tf_mode, or none where tf2_ros is not importable), the
# transforms broadcast, and the accepted poses whose TF was skipped because a lookup at the image
# stamp failed (the last reason in tf_last_skipped). Poses flagged uncertain are in neither count.
string tf_mode
uint64 tf_sent
uint64 tf_skipped
string tf_last_skipped
# Maps in memory (a map set loads them lazily, least recently used first; a single map: its id).
string[] loaded_maps
