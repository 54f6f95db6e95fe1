# Ground truth of one vehicle from the simulator (topic /truth/<vehicle>/state); simulated runs only.
std_msgs/Header header                    # stamp: simulated time; frame_id: world
string vehicle
geometry_msgs/Point position              # m, world frame
geometry_msgs/Quaternion orientation      # body to world
geometry_msgs/Vector3 velocity            # m/s, world frame
geometry_msgs/Vector3 angular_velocity    # rad/s, world frame
