"""The pure core every other package builds on: pytree dataclasses, rotation maths and physical
constants, heightfield queries, device sharding, config reading and the error classes."""
