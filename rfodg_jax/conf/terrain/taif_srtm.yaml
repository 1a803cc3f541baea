# The real SRTM GL1 DEM of the paper's Taif region (from the project's shared test data), no orthophoto.
defaults:
  - default
  - _self_
dem: ${oc.env:RFODG_SHARED_DATA,../shared/data}/dem/taif1_srtm1_epsg4326.tif
