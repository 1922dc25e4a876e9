# State of the EGM link between the PC and the ABB controller.

std_msgs/Header header
bool connected              # an EgmRobot packet arrived within the comm timeout
bool rapid_running          # controller reports RAPID execution running
bool motors_on              # controller reports motors on
bool convergence_met        # controller reports EGM convergence (mciConvergenceMet)
uint8 mci_state             # EgmMCIState: 0 undefined, 1 error, 2 stopped, 3 running
uint32 packets_received
uint32 packets_sent
uint32 packets_lost         # gaps in the controller's seqno
uint32 packets_foreign      # dropped unanswered: not from the controller the session is pinned to
uint32 packets_malformed    # failed to parse
float64 latency             # last reply time minus packet arrival time, s
float64 cycle_time          # mean interval between controller packets, s (controller's tm)
bool clipped                # the last command was clipped by a limit or the workspace box
string message
string controller           # address:port the EGM session is pinned to ('' while none)
string last_foreign_sender  # address:port of the last foreign packet ('' if none yet)
uint32 sessions             # sessions started (anchorings) since the bridge started
