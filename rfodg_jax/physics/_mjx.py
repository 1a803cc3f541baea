"""``from mujoco import mjx``, without the "Failed to import warp" lines it prints.

mujoco-mjx probes for its optional Warp backend at import and prints to stdout when Warp is
absent; the JAX backend this project uses does not need it, so the probe's output is muted.
"""

import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401
