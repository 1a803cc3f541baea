dir: rfodg_output/${trajectory.name}-seed${seed}  # relative to where you run the command; a -m sweep job: its own job folder
overwrite: false        # true: replace a different dataset already in dir
row_rate_hz: 200.0      # rows per second of flight (the IMU rate); divides physics.rate_hz
flights_per_shard: 16   # whole flights per Parquet shard
compression: zstd       # Parquet codec
shard_workers: 0        # Parquet shard writers beside the PNG pool; 0: a quarter of the cores (1-8)
progress: true
sweep_flight_id_stride: 1000000  # in a -m sweep, job k's flight ids start at k × this (no two jobs share an id)
