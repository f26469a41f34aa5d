"""The chaser sim server: PyBullet world, flight controller, intruder, camera, reward.

Importing it registers the Gymnasium env ``chaser/Chase-v0``.
"""

import gymnasium as gym

ENV_ID = "chaser/Chase-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="sim_server.env:ChaseEnv")
