"""The ``rfodg-generate`` job as named stages, and the in-memory stream built on the same stages."""
