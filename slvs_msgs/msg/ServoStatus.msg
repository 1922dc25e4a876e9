# State of the servo controller, published on every change and every iteration, and every
# status_period while idle (servo_controller: reliable, transient local, depth 10: a late
# joiner gets the last ten, newest last).

uint8 IDLE = 0              # no goal
uint8 WAITING_FEATURES = 1  # goal active, waiting for fresh valid features
uint8 MOVING = 2            # commanding a non-zero twist
uint8 SETTLING = 3          # step mode: stopped, waiting for the next capture
uint8 CONVERGED = 4         # error within tolerance; zero twist
uint8 ABORTED = 5           # stopped with a reason (divergence, lost features, timeout)
uint8 CANCELED = 6          # goal canceled by the client

float64 UNKNOWN_ERROR = -1.0  # position_error and angle_error before any valid features

std_msgs/Header header      # stamp = time of the status; frame_id = camera optical frame
uint8 state                 # one of the constants above
uint32 iteration            # control iterations of the current goal (idle: of the last one)
float64[5] error            # s - s*: [m, m, m, 1, 1] (zeros before any valid features)
float64 position_error      # max(|e_x|, |e_y|, |e_z|), m; UNKNOWN_ERROR before any valid set
float64 angle_error         # angle between current and desired axis direction, rad; ditto
string message              # human-readable detail (abort reason, ...)
uint32 rejected_features    # feature sets rejected for invalid or future stamps since start
