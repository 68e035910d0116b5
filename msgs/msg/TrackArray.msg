# The tracks of one window run. header.stamp is the query (newest) frame's stamp; header.frame_id
# is the frame the positions are expressed in (the input image's optical frame by default).
std_msgs/Header header

# Stamp of the anchor frame the tracks start from.
builtin_interfaces/Time anchor_stamp

dept3r_msgs/Track[] tracks
