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

Also on x86, XLA CPU's newer MLIR fusion emitters are turned off for its classic LLVM IR emitters
(``--xla_cpu_use_fusion_emitters=false``): on the default job (jax 0.10.2, 2-core CPU) they compile
the rollout in 28 % less CPU time and the renderer in 30 % less, and both run 20 % faster, with
the same rows and frames bit for bit (docs/performance.md#the-default-job). XLA aborts on a flag it
does not know, and newer XLA drops this one, so it is only added for the jaxlib releases known to
have it (0.5 to 0.10).

Where JAX can only run on the CPU (no GPU or TPU plugin installed, or ``JAX_PLATFORMS=cpu``),
LLVM optimises XLA's CPU code at level 1 instead of 3 (``--xla_backend_optimization_level=1``):
XLA's own HLO optimisations and fusion are unchanged, so the programs compute the same thing, and
compiling them is most of a small job's time on a fresh machine. On the default job (2-core CPU,
jax 0.10.2, empty caches) the first run took 49.3 and 44.4 s against 59.3 and 53.2 s at level 3
(interleaved), set-up 25 / 21 s against 34 / 30 s, with simulation and rendering as fast and every
row and frame the same bit for bit (docs/performance.md#the-default-job). On an accelerator machine
the flag is left alone: it would also apply to the GPU backend's code generation.

A user's own XLA_FLAGS are kept; a flag is only added when absent.
"""

import importlib.metadata
import importlib.util
import os
import pkgutil
import platform


def _jaxlib_minor() -> tuple[int, int] | None:
    """(major, minor) of the installed jaxlib, read without importing it (None: not found)."""
    try:
        return tuple(int(p) for p in importlib.metadata.version("jaxlib").split(".")[:2])
    except (importlib.metadata.PackageNotFoundError, ValueError):
        return None


def _cpu_only() -> bool:
    """JAX can only pick the CPU: JAX_PLATFORMS names only it, or no accelerator plugin is installed
    (the CUDA and ROCm plugins are modules of the ``jax_plugins`` namespace; TPUs come with libtpu)."""
    platforms = [p.strip().lower() for p in os.environ.get("JAX_PLATFORMS", "").split(",") if p.strip()]
    if platforms:
        return platforms == ["cpu"]
    if importlib.util.find_spec("libtpu") is not None:
        return False
    spec = importlib.util.find_spec("jax_plugins")
    if spec is None or not spec.submodule_search_locations:
        return True
    return not any(
        m.name.startswith(("xla_cuda", "xla_rocm")) for m in pkgutil.iter_modules(spec.submodule_search_locations)
    )


_FLAGS = {"xla_cpu_enable_concurrency_optimized_scheduler": "false"}
if _cpu_only():
    _FLAGS["xla_backend_optimization_level"] = "1"
if platform.machine().lower() in ("x86_64", "amd64"):
    _FLAGS["xla_cpu_max_isa"] = "AVX"
    if (0, 5) <= (_jaxlib_minor() or (0, 0)) <= (0, 10):
        _FLAGS["xla_cpu_use_fusion_emitters"] = "false"

for _name, _value in _FLAGS.items():
    if _name not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" --{_name}={_value}").strip()
