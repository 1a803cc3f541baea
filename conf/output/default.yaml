dir: rfodg_output/${trajectory.name}-seed${seed}  # relative to where you run the command
overwrite: false        # true: replace a different dataset already in dir
row_rate_hz: 200.0      # rows per second of flight (the IMU rate); divides physics.rate_hz
flights_per_shard: 16   # whole flights per Parquet shard
compression: zstd       # Parquet codec
progress: true
