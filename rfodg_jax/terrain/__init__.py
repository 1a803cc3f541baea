"""Terrain: GeoTIFF DEM / orthophoto → a metric world frame, a heightfield and a texture
(:mod:`.region`), the world frame itself (:mod:`.world_frame`), shaded relief (:mod:`.relief`) and
the embedded default region (:mod:`.default_region`)."""
