"""The scorer's settings, read from ``key=value`` options (``rfodg-score DATASET ESTIMATES key=value ...``).

Every option, its default and its meaning is listed in docs/scoring.md ("Options").
"""

from __future__ import annotations

import dataclasses
import math

from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from rfodg_jax.core.errors import RfodgError


class ScoreError(RfodgError):
    """Bad input to the scorer (a missing or unreadable estimates file, no usable columns, an
    unknown dataset, a bad option). The message names the file or option and the problem."""


KEYS = ("auto", "timestamp", "image_name")
POSITIONS = ("auto", "xyz", "lla")
SCOPES = ("all", "estimated")


@dataclasses.dataclass(frozen=True)
class ScoreConfig:
    """``out``: output folder (None: ``<dataset>/score/<estimates name>/``); ``key``: how estimates
    find their dataset row; ``position``: which position columns to read; ``flight_id``: the flight of
    files that carry no ``flight_id`` column; ``scope``: which flights count in coverage and
    ``recall_of_all`` (every dataset flight, or only the flights the estimates name);
    ``recall_thresholds_m``: horizontal-error thresholds of ``recall``; ``rpe_distances_m``: the
    RPE's path lengths; ``plots_flights``: flights that get figures (the first N scored); ``plots``:
    figures at all; ``verify``: check each dataset shard's sha256 against manifest.json before
    reading it (``verify=false`` or ``--no-verify`` skips it)."""

    out: str | None = None
    key: str = "auto"
    position: str = "auto"
    flight_id: int | None = None
    scope: str = "all"
    recall_thresholds_m: tuple = (1.0, 5.0, 10.0, 25.0)
    rpe_distances_m: tuple = (10.0, 100.0)
    plots: bool = True
    plots_flights: int = 4
    report_max_flights: int = 100
    verify: bool = True

    @classmethod
    def from_overrides(cls, overrides) -> ScoreConfig:
        """The config of ``key=value`` strings (dotted keys: ``plots.flights=2``,
        ``recall.thresholds_m=[1,2,3]``). Raises ScoreError naming a bad option."""
        bad = [o for o in overrides if "=" not in o]
        if bad:
            raise ScoreError(f"expected key=value options, got {bad}")
        try:
            c = OmegaConf.to_container(OmegaConf.from_dotlist(list(overrides)), resolve=True)
        except OmegaConfBaseException as e:
            raise ScoreError(f"options {list(overrides)}: {str(e).splitlines()[0]}") from None
        return cls.from_dict(_flatten(c))

    @classmethod
    def from_dict(cls, d: dict) -> ScoreConfig:
        """The config of a flat dict whose keys are the dotted option names (``plots.flights``)."""
        names = {
            "out": "out",
            "key": "key",
            "position": "position",
            "flight_id": "flight_id",
            "scope": "scope",
            "recall.thresholds_m": "recall_thresholds_m",
            "rpe.distances_m": "rpe_distances_m",
            "plots.enabled": "plots",
            "plots.flights": "plots_flights",
            "report.max_flights": "report_max_flights",
            "verify": "verify",
        }
        unknown = sorted(set(d) - set(names))
        if unknown:
            raise ScoreError(f"unknown option(s) {unknown}; known: {sorted(names)}")
        kw = {names[k]: v for k, v in d.items()}
        for k, choices in (("key", KEYS), ("position", POSITIONS), ("scope", SCOPES)):
            if k in kw and kw[k] not in choices:
                raise ScoreError(f"option {k}={kw[k]!r}: must be one of {', '.join(choices)}")
        for k in ("recall_thresholds_m", "rpe_distances_m"):
            if k in kw:
                kw[k] = _positive_list(kw[k], k)
        for k in ("plots_flights", "report_max_flights"):
            if k in kw and (not isinstance(kw[k], int) or isinstance(kw[k], bool) or kw[k] < 0):
                raise ScoreError(f"option {k}: must be an integer ≥ 0, got {kw[k]!r}")
        fo = kw.get("flight_id")
        if fo is not None and (not isinstance(fo, int) or isinstance(fo, bool)):
            raise ScoreError(f"option flight_id: must be an integer, got {kw['flight_id']!r}")
        for k, name in (("plots", "plots.enabled"), ("verify", "verify")):
            if k in kw and not isinstance(kw[k], bool):
                raise ScoreError(f"option {name}: must be true or false, got {kw[k]!r}")
        if "out" in kw and kw["out"] is not None:
            kw["out"] = str(kw["out"])
        return cls(**kw)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["recall_thresholds_m"] = list(self.recall_thresholds_m)
        d["rpe_distances_m"] = list(self.rpe_distances_m)
        return d


def _flatten(c, prefix="") -> dict:
    out = {}
    for k, v in (c or {}).items():
        name = f"{prefix}{k}"
        if isinstance(v, dict) and name in ("plots", "recall", "rpe", "report"):
            out.update(_flatten(v, name + "."))
        elif name == "plots" and isinstance(v, bool):
            out["plots.enabled"] = v  # plots=false is plots.enabled=false
        else:
            out[name] = v
    return out


def _positive_list(v, name) -> tuple:
    vals = v if isinstance(v, (list, tuple)) else [v]
    try:
        out = tuple(sorted({float(x) for x in vals}))
    except (TypeError, ValueError):
        raise ScoreError(f"option {name}: expected a list of numbers, got {v!r}") from None
    if not out or any(not math.isfinite(x) or x <= 0 for x in out):
        raise ScoreError(f"option {name}: expected positive numbers, got {v!r}")
    return out
