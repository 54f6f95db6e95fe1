"""The PyBullet replica of the lab: room, wooden bars, vehicles, simulated VICON, radio, cameras."""
