# Terrain. dem: null uses the embedded default region (a synthetic stand-in for the paper's Taif
# region, generated and cached on first use). Any single-band elevation GeoTIFF works, e.g.
#   terrain.dem=../shared/data/dem/taif1_srtm1_epsg4326.tif
dem: null
ortho: null               # RGB(A) GeoTIFF, any CRS; null: shaded relief derived from the DEM
resolution_m: null        # world-grid pixel size; null: the source DEM's finer pixel size in metres
ortho_resolution_m: 1.0   # orthophoto pixel size in the world frame (rounded to nest in the DEM grid)
relief_resolution_m: null # shaded-relief pixel size when there is no orthophoto; null: the DEM's
cache_dir: null           # default region cache; null: $RFODG_CACHE_DIR or ~/.cache/rfodg_jax
