# A setpoint sent to one vehicle (topic /<vehicle>/setpoint), world frame, z up.
std_msgs/Header header                # stamp: fleet-clock time it was sent; frame_id: world
geometry_msgs/Point position          # m
geometry_msgs/Vector3 velocity        # m/s
geometry_msgs/Vector3 acceleration    # m/s^2
float64 yaw                           # rad, about z from the x axis
