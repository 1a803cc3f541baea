# A generic 1.5 kg quadrotor (X layout, PX4 motor order), thrust-to-weight ≈ 2.2.
name: quad_1p5kg
mass_kg: 1.5
inertia_kgm2: [0.029, 0.029, 0.055]   # principal moments about body x, y, z
arm_length_m: 0.25
max_thrust_per_rotor_n: 8.0
yaw_moment_coeff_m: 0.016             # rotor reaction torque per newton of thrust
motor_time_constant_s: 0.02           # first-order motor lag; 0 for instant thrust
collision_radius_m: 0.3               # sphere enclosing airframe and props (contact and crash check)
body_half_size_m: [0.12, 0.12, 0.04]  # visual only
