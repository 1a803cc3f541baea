"""JAX's persistent compilation cache for the command-line jobs.

Compiling the rollout and the renderer is most of a small job's time (10–25 s). With the cache on,
a later job that compiles the same programs (same shapes, same settings, same jax and jaxlib) loads
them from disk: every job of a sweep after the first, and every rerun. It lives beside the default
region's cache (``$RFODG_CACHE_DIR/xla`` or ``terrain.cache_dir``); ``RFODG_XLA_CACHE=0`` turns it
off, ``RFODG_XLA_CACHE=/some/dir`` moves it. JAX keys the entries by program, backend and versions,
so a stale entry is never used.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import jax

log = logging.getLogger("rfodg_jax")


def enable(cache_root: Path) -> Path | None:
    """Turn the cache on under ``cache_root / "xla"`` (or $RFODG_XLA_CACHE); returns the folder, or
    None when it is off or the folder cannot be made."""
    choice = os.environ.get("RFODG_XLA_CACHE", "")
    if choice.lower() in ("0", "false", "off", "no"):
        return None
    folder = Path(choice).expanduser() if choice else Path(cache_root) / "xla"
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        log.warning("compilation cache off: cannot create %s (%s)", folder, e.strerror or e)
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)  # the small programs are not worth a file
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder
