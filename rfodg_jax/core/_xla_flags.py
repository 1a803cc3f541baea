"""XLA flags that must be set before JAX initialises its backend.

jaxlib 0.10.x on CPU can hang forever inside XLA's concurrency-optimised scheduler for batches of
about 3000+ worlds (measured for this project, see docs/mjx-notes.md); turning that scheduler off fixes
it at no measurable cost.

On x86, XLA CPU lets LLVM contract a multiply and an add into one fused multiply-add (FMA, AVX2)
wherever it likes, and where it does depends on how the elementwise ops were fused and vectorised,
which depends on the shapes, the batch of flights included: the same flight's values then change in
their last bits with ``physics.batch_size`` (issue 20), and the closed loop amplifies that. Capping
the instruction set at AVX (no FMA) rounds every product, so with the per-flight sums and products
of :mod:`rfodg_jax.core.math3d` (no dots or reductions in the step) and a compiled batch of at least
2 a device (:func:`rfodg_jax.core.sharding.round_batch`) a flight's rows are bitwise the same
whatever the batch size. XLA_FLAGS=--xla_cpu_max_isa=AVX2 (or higher) takes the speed back.

A user's own XLA_FLAGS are kept; a flag is only added when absent.
"""

import os
import platform

_FLAGS = {"xla_cpu_enable_concurrency_optimized_scheduler": "false"}
if platform.machine().lower() in ("x86_64", "amd64"):
    _FLAGS["xla_cpu_max_isa"] = "AVX"

for _name, _value in _FLAGS.items():
    if _name not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" --{_name}={_value}").strip()
