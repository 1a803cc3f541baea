#!/usr/bin/env python
"""Export a dataset: python scripts/export.py <dataset> format=csv|rosbag|kml [out=DIR] [flights=[0,1]]."""

import sys

from rfodg_jax.export.cli import main

if __name__ == "__main__":
    sys.exit(main())
