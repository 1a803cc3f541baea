"""Console entry points. ``rfodg-generate`` / ``python scripts/generate.py`` run the main job."""

from __future__ import annotations

import gc
import logging
import sys

import hydra
from omegaconf import DictConfig

from rfodg_jax.core.config import CONF_PATH

CONF_DIR = str(CONF_PATH)
log = logging.getLogger("rfodg_jax")


def main() -> None:
    """``rfodg-generate [key=value ...]``: a command line whose overrides do not even compose (a
    typed key given the wrong type, an unknown key) is one line and exit 2, like every other bad
    input; then Hydra runs the job."""
    problem = override_problem(sys.argv[1:])
    if problem:
        print(f"rfodg-generate: error: {problem}", file=sys.stderr)
        sys.exit(2)
    _hydra_main()


def override_problem(args: list[str]) -> str | None:
    """Why the config does not compose with these overrides (None: it does, or the command line
    is one Hydra interprets beyond plain overrides — flags, a -m sweep — and reports itself)."""
    if not args or any(a.startswith("-") or "=" not in a or a.startswith(("hydra.", "hydra/", "+hydra")) for a in args):
        return None
    from hydra import compose, initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    try:
        with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
            compose(config_name="config", overrides=list(args))
    except (HydraException, OmegaConfBaseException) as e:
        # Hydra says which override failed (and how to add a new key); OmegaConf says why
        said = " ".join(line.strip() for line in str(e).strip().splitlines() if line.strip())
        cause = e.__cause__
        if isinstance(cause, OmegaConfBaseException) and str(cause).strip():
            said = f"{said.rstrip('.')}: {str(cause).strip().splitlines()[0]}"
        return said or type(e).__name__
    return None


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="config")
def _hydra_main(cfg: DictConfig) -> None:
    # Libraries (JAX, MJX) chat at INFO on the root logger; keep their warnings, show our progress.
    logging.getLogger().setLevel(logging.WARNING)
    log.setLevel(logging.INFO)
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    from rfodg_jax.core.errors import RfodgError
    from rfodg_jax.job import compile_cache
    from rfodg_jax.job.generate import generate
    from rfodg_jax.terrain import default_region

    collect_less()
    hc = HydraConfig.get()
    compile_cache.enable(default_region.cache_dir((cfg.get("terrain") or {}).get("cache_dir")).parent)
    try:
        sweep = None
        if hc.mode == RunMode.MULTIRUN:
            from rfodg_jax.job import sweep as sweep_mod

            sweep = sweep_mod.prepare_job(cfg, hc)
        out = generate(cfg, sweep=sweep)
        print(f"dataset written to {out}")
        if sweep is not None:
            sweep_mod.write_index(sweep["sweep_dir"])
        ev = cfg.get("evaluate")
        if ev is not None and ev.get("after_generate"):
            from rfodg_jax.evaluation.cli import run_and_report
            from rfodg_jax.evaluation.config import EvalConfig

            status = run_and_report(out, EvalConfig.from_cfg(ev))
            if status:
                sys.exit(status)
    except RfodgError as e:
        print(f"rfodg-generate: error: {e}", file=sys.stderr)
        sys.exit(2)


def collect_less(gen0_threshold: int = 10_000) -> None:
    """Python's cyclic garbage collector, set for a process that traces large JAX programs.

    Tracing the rollout and the renderer makes millions of small objects, and by default (700
    allocations) the collector ran 1,460 times in a first default run, 10 of them full passes over
    every object the imports had made (JAX, MJX, SciPy...): 1.6 s, holding the GIL that the
    compile threads' tracing needs. The modules' objects are moved out of its reach
    (``gc.freeze``: they live as long as the process anyway) and the youngest generation is
    collected every ``gen0_threshold`` allocations: 0.5 s in 44 passes, with the same dataset.
    Garbage in reference cycles is still collected, only later. Frozen once a process: a sweep's
    later jobs (Hydra's basic launcher runs them in this process) freeze nothing of the earlier ones'."""
    if gc.get_freeze_count() == 0:
        gc.freeze()
    g0, g1, g2 = gc.get_threshold()
    gc.set_threshold(max(g0, gen0_threshold), g1, g2)


if __name__ == "__main__":
    main()
