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
