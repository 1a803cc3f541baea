"""rfodg-jax: batched synthetic UAV localization datasets over real terrain.

The public API (the commands ``rfodg-generate``, ``rfodg-evaluate`` and ``rfodg-export`` are built
on it)::

    from rfodg_jax import Dataset, evaluate, generate, stream

    root = generate(cfg)                  # run the job for a composed Hydra config → dataset folder
    for chunk in stream(cfg): ...         # the same flights as device arrays, chunk by chunk, no disk
    ds = Dataset(root)                    # read a dataset: manifest, flights' rows, frames
    result = evaluate(root)               # the paper's checks → root/eval/metrics.json, report.md

The names load their modules on first use, so ``import rfodg_jax`` stays cheap (no JAX start-up).
The package layout is described in docs/architecture.md.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from rfodg_jax.core import _xla_flags  # noqa: F401  (must run before JAX starts its backend)
from rfodg_jax.core import schema as _schema

_schema.register()  # the config groups' structured configs, before any Hydra composition

__version__ = "0.1.0"
__all__ = ["Dataset", "__version__", "evaluate", "generate", "score", "stream"]

_LAZY = {
    "generate": ("rfodg_jax.job.generate", "generate"),
    "stream": ("rfodg_jax.job.stream", "stream"),
    "Dataset": ("rfodg_jax.dataset.reader", "Dataset"),
    "evaluate": ("rfodg_jax.evaluation.run", "evaluate"),
    "score": ("rfodg_jax.scoring.run", "score"),
}

if TYPE_CHECKING:
    from rfodg_jax.dataset.reader import Dataset
    from rfodg_jax.evaluation.run import evaluate
    from rfodg_jax.job.generate import generate
    from rfodg_jax.job.stream import stream


def __getattr__(name: str):
    if name in _LAZY:
        module, attr = _LAZY[name]
        value = getattr(importlib.import_module(module), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'rfodg_jax' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
