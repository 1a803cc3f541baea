"""Rendering: the downward camera's RGB and metric-depth frames, ray-marched through the textured
heightfield in JAX (raymarch), with optional per-flight appearance variation (appearance), written
as PNG by a worker pool (frames)."""
