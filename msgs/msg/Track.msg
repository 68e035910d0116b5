# One dense 3D point track: the scene point seen at pixel (u, v) of its anchor frame, followed
# through the sliding window. Positions are in the frame_id of the enclosing TrackArray header,
# at the model's scale (up to an unknown factor unless WindowState says otherwise). Tracks come
# from the motion head (positions at the anchor and query times) or from the track head
# (positions at every window time, with visibility).

# Stable while the anchor frame stays in the window; a new anchor starts new ids.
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
