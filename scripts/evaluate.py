#!/usr/bin/env python
"""Evaluate a dataset: python scripts/evaluate.py <dataset> [--out DIR] [--strict] [key=value ...]."""

import sys

from rfodg_jax.evaluation.cli import main

if __name__ == "__main__":
    sys.exit(main())
