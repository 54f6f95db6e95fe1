# A physical contact from the simulator (topic /truth/contacts); simulated runs only.
std_msgs/Header header        # stamp: simulated time; frame_id: world
string body_a                 # e.g. a vehicle name, "floor", "bar_3"
string body_b
geometry_msgs/Point position  # m, contact point on body_a, world frame
float64 normal_force          # N
