"""The algorithms of the paper: probabilistic swarm guidance (PSG) and MPC-SCP.

Pure numpy: no PyBullet, no MAVSDK, no files. Numbers in, numbers out (SI units, world frame z up).
"""
