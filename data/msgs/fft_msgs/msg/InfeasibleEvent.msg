# The planner could not do what was asked (topic /events/infeasible).
std_msgs/Header header        # stamp: fleet-clock time of the event
string vehicle                # vehicle name ("" for all)
string stage                  # which planner stage, e.g. "scp", "mpc", "psg"
string reason                 # short machine-readable reason, e.g. "qp_infeasible", "not_converged"
string detail
uint32 iteration              # planner iteration at which it happened
