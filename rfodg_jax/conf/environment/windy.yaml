# Wind, turbulence and gusts on every flight, drawn per flight from (seed, flight_id); see README: Wind.
wind:
  enabled: true
  speed_mps: [2.0, 8.0]          # mean wind at reference_height_m
  direction_deg: [0.0, 360.0]    # where it blows from, clockwise from north
  profile: log                   # constant | log | power, in height above the terrain
  reference_height_m: 10.0
  roughness_m: 0.03              # z0 of the log profile (open desert / grass)
  power_exponent: 0.14           # α of the power profile
  turbulence: light              # none | light | moderate | severe (Dryden, MIL-F-8785C; W20 15 / 30 / 45 kt)
  turbulence_scale: [0.5, 1.0]   # σ multiplier drawn per flight
  gusts_per_min: 1.0             # 1 − cos discrete gusts, Poisson onsets
  gust_amplitude_mps: [2.0, 5.0]
  gust_duration_s: [2.0, 6.0]
  drag_linear_n_per_mps: 0.25    # F = -(c_lin + c_quad |v_rel|) v_rel on the 1.5 kg airframe
  drag_quadratic_n_per_mps2: 0.03
