# One iteration of probabilistic swarm guidance (topic /guidance/psg).
# Arrays are indexed like `vehicles`; a bin of -1 means outside the grid.
std_msgs/Header header        # stamp: fleet-clock time of the decision
uint32 iteration              # PSG iteration, from 0
float64 hellinger_distance    # D_H(pi, swarm histogram) over all agents, in [0, 1]
string[] vehicles
int32[] current_bins          # bin each agent was in when it decided
int32[] target_bins           # bin each agent was sent to
float64[] xi                  # each agent's own Hellinger estimate xi_j (empty if not known)
