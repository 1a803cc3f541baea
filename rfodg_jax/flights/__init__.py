"""What each flight flies: the paper's parametric references (:mod:`.parametric`), piecewise
polynomial paths (:mod:`.waypoint_path`), placement over the terrain (:mod:`.placement`) and
user-defined missions (:mod:`.missions`)."""
