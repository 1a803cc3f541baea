"""rfodg-jax: batched synthetic UAV localization datasets over real terrain."""

from rfodg_jax.core import _xla_flags  # noqa: F401  (must run before JAX starts its backend)

__version__ = "0.1.0"
