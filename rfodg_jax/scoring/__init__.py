"""Scoring a localizer against a dataset's ground truth (``rfodg-score``, docs/scoring.md).

    from rfodg_jax.scoring import score

    res = score("rfodg_output/mixed-seed0", "my_localizer.csv", ["plots.flights=2"])
    res["metrics"]["overall"]["horizontal_error"]["rmse_m"], res["out"]  # → <dataset>/score/my_localizer/

Modules: ``estimates`` (reading CSV / Parquet / TUM files), ``truth`` (the dataset side), ``match``
(estimates → dataset rows), ``align`` (Umeyama SE(3) / Sim(3)), ``metrics``, ``report``
(metrics.json frame, report.md), ``figures``, ``run`` (``score``), ``cli`` (``rfodg-score``).
"""

from __future__ import annotations

from rfodg_jax.scoring.config import ScoreConfig, ScoreError
from rfodg_jax.scoring.run import score

__all__ = ["ScoreConfig", "ScoreError", "score"]
