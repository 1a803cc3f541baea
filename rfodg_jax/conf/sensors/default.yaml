# The sensor suite (defaults from the paper / OS-RFODG; units in the names). noise: false gives a
# noise-free (ground-truth) sensor. dropout: outages written as NaN, keeping the last good stamp.
imu:                      # at the centre of mass, body frame (imu_link)
  rate_hz: 200.0
  noise: true
  accel_noise_sigma_mps2: 0.01        # white noise, σ per sample at rate_hz (density σ/√rate)
  gyro_noise_sigma_radps: 0.001
  accel_bias_turn_on_sigma_mps2: 0.05 # MPU-6050 class, after the usual start-up calibration
  gyro_bias_turn_on_sigma_radps: 0.005
  accel_bias_random_walk_mps2_per_sqrt_s: 0.0006
  gyro_bias_random_walk_radps_per_sqrt_s: 0.00003
  mount: {translation_m: [0.0, 0.0, 0.0], rpy_rad: [0.0, 0.0, 0.0]}
  dropout: {rate_per_s: 0.0, duration_s: [1.0, 5.0]}
gps:                      # antenna at gps_link
  rate_hz: 5.0
  noise: true
  horizontal_sigma_m: 2.0             # per horizontal axis (east, north), total of both terms
  vertical_sigma_m: 3.0
  correlated_fraction: 0.8            # share of the variance in the slowly varying Gauss–Markov term
  correlation_time_s: 60.0
  mount: {translation_m: [0.0, 0.0, 0.1], rpy_rad: [0.0, 0.0, 0.0]}
  dropout: {rate_per_s: 0.0, duration_s: [5.0, 30.0]}
baro:                     # static pressure at the centre of mass
  rate_hz: 50.0
  noise: true
  altitude_noise_sigma_m: 0.1         # σ of the pressure noise, as metres of altitude
  drift_pa_per_sqrt_s: 0.2            # random-walk drift of the pressure reading
  temperature_offset_k: 0.0           # site air temperature minus ISA (e.g. +15 on a desert afternoon)
  sea_level_pressure_pa: 101325.0     # the site's QNH; the altimeter assumes 101325 Pa
  dropout: {rate_per_s: 0.0, duration_s: [1.0, 5.0]}
lidar:                    # downward range finder at lidar_link, beam along the link's -z
  rate_hz: 10.0
  noise: true
  range_noise_sigma_m: 0.02
  min_range_m: 0.1
  max_range_m: 120.0
  march_steps: 128                    # ray-march samples before bisection
  mount: {translation_m: [0.0, 0.0, -0.1], rpy_rad: [0.0, 0.0, 0.0]}
  dropout: {rate_per_s: 0.0, duration_s: [0.5, 2.0]}
camera:                   # trigger and model; frames are drawn by the rendering stage
  enabled: true
  rate_hz: 1.0                        # must divide output.row_rate_hz; or every_n_rows (and rate_hz: null)
  every_n_rows: null
  width: 320
  height: 240
  fx: 277.19
  fy: 277.19
  cx: 160.0
  cy: 120.0
  distortion: [0.0, 0.0, 0.0, 0.0, 0.0]   # plumb_bob k1 k2 t1 t2 k3
  mount: {translation_m: [0.1, 0.0, -0.05], rpy_rad: [0.0, 1.5708, 0.0]}
