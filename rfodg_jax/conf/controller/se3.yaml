# Geometric SE(3) tracking controller with flatness feed-forward; gains as natural frequencies.
name: se3
position_freq_radps: 3.0
position_damping: 1.0
attitude_freq_radps: 18.0
attitude_damping: 0.9
yaw_freq_radps: 6.0
yaw_damping: 1.0
