"""User-defined missions: QGroundControl plans, KML and CSV waypoint lists (read), resolved against
the DEM (resolve), turned into smooth, feasible references (path) that the batched controller flies."""
