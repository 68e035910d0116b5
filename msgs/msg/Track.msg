# One 3D point track: a scene point followed over time. Within one TrackArray it is the point
# seen at pixel (u, v) of the window's oldest frame (the anchor), followed through the window.
# Positions are in the frame_id of the enclosing TrackArray header, at the model's scale (up to
# an unknown factor unless WindowState says SCALE_METRIC). Tracks come from the motion head
# (positions at the anchor and query times) or from the track head (positions at every window
# time, with visibility).

# Unique for the life of the node (never given to another track, also across parameter
# changes), and kept across runs for as long as the point is followed: the track's pixel in the
# next window's oldest frame becomes its anchor there. A track ends when that pixel leaves the
# image, falls under the confidence threshold or is not visible there; grid cells without a
# live track start new ids.
uint64 id

# Pixel of the anchor frame (input image pixels, origin at the centre of the top-left pixel).
float32 u
float32 v

# stamps[i] is the time of positions[i] (a window frame's stamp), oldest first.
builtin_interfaces/Time[] stamps
geometry_msgs/Point[] positions

# Per-position confidence of the model (larger is more confident). From the motion head: its
# confidence (above 1, not a probability); from the track head: visibility x confidence, in (0, 1).
float32[] confidences

# visible[i]: whether the point is seen at positions[i] (the track head's visibility is at least
# 0.5); the position of a hidden point is the tracker's guess. Motion-head tracks are all visible.
bool[] visible
