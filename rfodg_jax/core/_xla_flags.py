"""XLA flags that must be set before JAX initialises its backend.

jaxlib 0.10.x on CPU can hang forever inside XLA's concurrency-optimised scheduler for batches of
about 3000+ worlds (measured for this project, see docs/mjx-notes.md); turning that scheduler off fixes
it at no measurable cost. A user's own XLA_FLAGS are kept; the flag is only added when absent.
"""

import os

_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"

if "xla_cpu_enable_concurrency_optimized_scheduler" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FLAG).strip()
