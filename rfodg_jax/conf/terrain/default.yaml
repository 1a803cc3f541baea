# Terrain: the DEM and orthophoto; dem: null uses the embedded default region. Any single-band
# elevation GeoTIFF works, e.g.  terrain.dem=../shared/data/dem/taif1_srtm1_epsg4326.tif
# Every key with its type, default and meaning: rfodg_jax/core/schema.py (TerrainConf); this file
# starts from it and sets only what this variant changes.
defaults:
  - base
  - _self_
