# teleop_msgs/msg/Input: one accepted operator target, logged at the tick that accepted it.
std_msgs/Header header      # stamp = that tick's deadline (ns since the Unix epoch); frame_id = the URDF root link
string session              # sender session id (UTF-8, at most 64 bytes)
int64 seq                   # its sequence number
float64 recv_s              # local receive time, monotonic s (the kernel's stamp for UDP)
int64 recv_tick             # the executed tick that accepted it
uint8 mode                  # 0 absolute, 1 relative (clutch)
bool engaged                # deadman / clutch
geometry_msgs/Pose pose     # as received: position m, quaternion xyzw
