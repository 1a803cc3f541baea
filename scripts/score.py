#!/usr/bin/env python
"""Score a localizer against a dataset: python scripts/score.py DATASET ESTIMATES [...] [key=value ...]
(the same command as rfodg-score; docs/scoring.md)."""

import sys

from rfodg_jax.scoring.cli import main

if __name__ == "__main__":
    sys.exit(main())
