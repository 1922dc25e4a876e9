# The pipe's cylinder axis in the camera optical frame (z forward, x right, y down).
# The axis is the line (x_o + u y, y, z_o + w y) for all y: it passes through `point`
# on the plane y = 0 with direction (u, 1, w).

std_msgs/Header header      # stamp = phase map stamp (last exposure); frame_id = camera optical frame
geometry_msgs/Point point   # (x_o, 0, z_o), axis point on the camera plane y = 0, m
float64 u                   # direction x component per unit y, dimensionless
float64 w                   # direction z component per unit y, dimensionless
float64 radius              # pipe radius used (model) or fitted, m
float64 fit_residual        # RMS residual of the fit, m
uint32 points_used          # surface points (or generatrix points) that entered the fit
string method               # extraction method: "generatrix" or "cylinder_fit"
bool valid                  # false: the numbers above carry no meaning
string reason               # why invalid; empty when valid
