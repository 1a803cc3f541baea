# The evaluation (rfodg-evaluate <dataset>, or after the job with after_generate: true).
after_generate: false     # run the evaluation on the dataset when the job finishes
out: null                 # null: <dataset>/eval
strict: false             # true: a failed consistency check makes the command exit non-zero
dem: null                 # DEM for the elevation check; null: the manifest's source_dem, else region/dem.tif
kml_every_s: 1.0          # true-path vertex spacing in the KML files (GPS: every fix)
verify_checksums: true    # recompute every shard's sha256
progress: true
sift:
  frames_per_flight: 4    # frames registered per flight, evenly spaced (0: skip the image-to-map check)
  ratio: 0.75             # Lowe's ratio test
  ransac_px: 3.0          # RANSAC reprojection threshold, frame pixels
  margin_m: 30.0          # the map crop extends this far beyond the frame's footprint (the prior's uncertainty)
  min_matches: 8
plots:
  enabled: true
  profiles: 6             # per-flight elevation profiles (the first flights, like the paper's Figs. 7-12)
  paths_3d: 3             # flights in the 3-D path plot
  sift_figures: 2         # SIFT correspondence figures (like the paper's Figs. 14-15)
