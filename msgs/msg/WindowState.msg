# State of one run of the model over the sliding window. header.stamp is the query frame's
# stamp; header.frame_id is the reconstruction world frame (the camera of window frame 0,
# OpenCV axes: x right, y down, z forward).

uint8 SCALE_UP_TO_FACTOR=0
uint8 SCALE_METRIC=1

std_msgs/Header header

# Stamps of the window's frames, oldest first.
builtin_interfaces/Time[] stamps

# World-from-camera pose of each window frame (same order as stamps).
geometry_msgs/Pose[] camera_poses

# Predicted pinhole intrinsics per frame, row-major 3x3 (9 values per frame), in pixels of the
# model input (input_width x input_height, after resize and centre crop).
float64[] intrinsics
uint32 input_width
uint32 input_height

# Index into stamps of the query frame (the newest frame).
uint32 query_index

# SCALE_UP_TO_FACTOR: geometry is at the model's normalised scale, up to an unknown factor.
# SCALE_METRIC: metres, the run scaled by the depth images of depth_topic.
uint8 scale_convention

# Wall time of the model forward pass(es) of this run.
builtin_interfaces/Duration inference_latency

# Counts runs since start; reset is true for the first run after a window reset.
uint64 window_index
bool reset

# The run's place in the persistent odometry frame odom_frame (REP-103 axes, x forward, y
# left, z up, at the first camera's pose): a point p of this run's world (header.frame_id) is
# odom_scale * R p + t in odom_frame, with R the orientation and t the position of
# odom_from_world.
string odom_frame
geometry_msgs/Pose odom_from_world
float64 odom_scale

# Runs are chained into segments. A run starts a new segment (new_segment) when it is the
# first, follows a window reset, shares no frame with the previous run, or the fit on the
# shared frames fails (too few inliers); segment counts the segments since start. A new
# segment goes on from the last pose, so odom_frame itself never jumps back.
uint32 segment
bool new_segment

# The fit to the previous run: correspondences (the shared frames' confident, static points
# and camera centres), how many of them agreed, and their RMS residual in odom_frame units.
uint32 fit_correspondences
uint32 fit_inliers
float64 fit_rms
