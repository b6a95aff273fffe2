# teleop_msgs/msg/Tick: one per executed control tick (loop timing, IK statistics, status).
std_msgs/Header header      # stamp = the tick's deadline (ns since the Unix epoch); frame_id = the URDF root link
int64 tick                  # executed-tick index, 0, 1, 2, ... contiguous
int64 deadline_index        # the loop's deadline index (skips missed deadlines)
float64 deadline_s          # the deadline on the loop's monotonic clock, s
float64 lateness_s          # wake time - deadline, s
float64 compute_s           # compute time of the PREVIOUS tick, s
uint8 status                # teleop.control.controller.Status
uint8 ctl_mode              # 0 track, 1 hold, 2 halt
uint8 ref_kind              # 0 none, 1 interpolated, 2 extrapolated, 3 held
uint8 method                # index into teleop.ik.methods.METHODS
uint16 iterations           # IK steps taken this tick
bool has_target             # a target was accepted at this tick
float64 err_pos_m           # |p_goal - p_ee|, m
float64 err_rot_rad         # angle(R_ee^T R_goal), rad
geometry_msgs/Pose goal     # the controller's goal (after the clutch), root frame; NaN without a goal
