"""User-defined missions: QGroundControl plans, KML and CSV waypoint lists (read), resolved against
the DEM and turned into flights (plan), as smooth, feasible references (path) that the batched controller flies."""
