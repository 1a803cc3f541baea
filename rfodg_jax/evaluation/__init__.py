"""Evaluation: the paper's three checks and our consistency checks on a written dataset.

- :mod:`.config`        the settings (the ``evaluate`` group, ``core/schema.py``)
- :mod:`.raster`        GeoTIFF sampling with rasterio (bilinear, any CRS), independent of the engine
- :mod:`.reference`     each flight's planned reference rebuilt from the manifest; cross-track error
- :mod:`.elevation`     terrain profiles from the dataset against the source DEM (paper 4.3.2, Table 5)
- :mod:`.image_to_map`  SIFT registration of frames to the orthophoto (paper 4.3.3, Table 6)
- :mod:`.consistency`   kinematics, IMU vs truth, measured noise vs configured, rates, stamps, files
- :mod:`.plots`         matplotlib figures
- :mod:`.report`        metrics.json and report.md
- :mod:`.run`           the whole evaluation of a dataset; :mod:`.cli` is ``rfodg-evaluate``
"""
