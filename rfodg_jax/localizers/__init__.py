"""Baseline localizers for GNSS-denied flight, run on a written dataset and writing an estimates
file that ``rfodg-score`` reads (docs/localization.md):

- :mod:`.trn`  terrain-referenced navigation: a particle filter on barometric altitude minus the
  LiDAR range against the DEM (TERCOM / SITAN), vectorized in JAX over flights and particles
- :mod:`.run`  reading a dataset, running a baseline over its flights, writing the estimates CSV
"""
