# Visual servo features s = [x_o, y_s, z_o, u, w] in the camera optical frame.
# Axis: (x_o + u y, y, z_o + w y); seam centre at camera y = y_s.

std_msgs/Header header              # stamp = phase map stamp; frame_id = camera optical frame
float64 x_o                         # axis x on the plane y = 0, m
float64 y_s                         # seam centre y, m
float64 z_o                         # axis z on the plane y = 0, m
float64 u                           # axis direction dx/dy, dimensionless
float64 w                           # axis direction dz/dy, dimensionless
bool valid                          # false: never servo on these numbers
string reason                       # why invalid; empty when valid
builtin_interfaces/Time axis_stamp  # stamp of the CylinderAxis these came from
builtin_interfaces/Time seam_stamp  # stamp of the SeamCenter these came from
