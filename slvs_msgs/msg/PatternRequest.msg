# Request to display (or, in simulation, render) one fringe pattern and expose one frame.
# The simulated camera answers with an Image on camera/image_raw whose header.stamp
# equals this request's header.stamp, so the trigger driver can match the two.

std_msgs/Header header  # stamp = time of the request; frame_id = projector optical frame
uint32 sequence_id      # capture sequence this pattern belongs to
uint16 index            # 0-based frame index within the sequence
uint16 count            # number of frames in the whole sequence
FringePattern pattern   # what to project
float64 exposure_time   # s, camera exposure for this frame; 0 = the simulated camera's nominal exposure
