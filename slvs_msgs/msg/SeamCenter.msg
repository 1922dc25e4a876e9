# The weld seam (I-groove gap) centre in the camera optical frame.

std_msgs/Header header      # stamp = phase map stamp; frame_id = camera optical frame
geometry_msgs/Point point   # seam centre: the point of the pipe axis in the middle of the gap, m
float64 width               # gap width along the pipe axis, m
uint32 points_used          # image rows / samples that located the gap
bool valid                  # false: the numbers above carry no meaning
string reason               # why invalid; empty when valid
