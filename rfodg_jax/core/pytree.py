"""Small frozen dataclasses that are JAX pytrees (the Brax / MJX style of state)."""

import dataclasses

import jax


def pytree_dataclass(cls):
    """Make ``cls`` a frozen dataclass registered as a pytree.

    Fields declared with ``dataclasses.field(metadata={"static": True})`` are static (part of the
    tree structure, hashed by jit); all others are array leaves.
    """
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    data = [f.name for f in fields if not f.metadata.get("static", False)]
    meta = [f.name for f in fields if f.metadata.get("static", False)]
    return jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)
