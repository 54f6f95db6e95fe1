# What was flown: written once, as the first message of a bag (topic /run/info).
# It travels inside the MCAP file, so a bag cut short by a crash still says what it holds.
std_msgs/Header header        # stamp: fleet-clock start of the recording; frame_id: world
string experiment_name        # experiment file stem, e.g. "C"
string experiment_file        # full text of the experiment file (TOML)
uint64 seed                   # seed of the run's numpy Generator
string project_version        # fft-replica version (and git commit when known)
string backend                # "sim", "ideal", "mavsdk", "replay", ...
bool simulated                # true: the /truth/ namespace is ground truth from the simulator
string[] vehicles             # vehicle names, in the order of every array of the run
float64 clock_step_s          # lockstep clock step, s (now = k * step); 0 for a wall clock
int64 time_origin_ns          # bag time of fleet-clock t = 0: t = (stamp - time_origin_ns) * 1e-9 s
