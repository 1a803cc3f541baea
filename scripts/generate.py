#!/usr/bin/env python
"""Generate a dataset (the main job). Same as the ``rfodg-generate`` console script.

python scripts/generate.py                                   # default region, 8 flights × 60 s
python scripts/generate.py trajectory.num_flights=4096 output.dir=/data/x
python scripts/generate.py terrain.dem=path/to/dem.tif terrain.ortho=path/to/ortho.tif
"""

from rfodg_jax.job.cli import main

if __name__ == "__main__":
    main()
