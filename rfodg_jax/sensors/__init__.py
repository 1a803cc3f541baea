"""Sensor models: pure JAX functions of the true state, the time and a PRNG key, for one flight.

One module per sensor (imu, gps, barometer, lidar, camera), plus the shared clock (schedule),
dropouts, mounts and the suite that runs them all inside the physics scan (suite).
"""
