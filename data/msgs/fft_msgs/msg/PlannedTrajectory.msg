# A trajectory planned for one vehicle (topic /<vehicle>/plan), world frame, z up.
# Constant acceleration on [times[k], times[k+1]); K = len(times) samples.
# positions, velocities and accelerations hold K x 3 values, row-major (x0 y0 z0 x1 ...).
std_msgs/Header header        # stamp: fleet-clock time the plan was made
string vehicle
float64[] times               # s, fleet clock
float64[] positions           # m
float64[] velocities          # m/s
float64[] accelerations       # m/s^2
bool converged                # the planner's convergence flag
uint32 iterations             # planner iterations (SCP), 0 if not applicable
