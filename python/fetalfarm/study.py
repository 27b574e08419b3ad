"""A finished calibration study, as the farm and ``calibrate`` return it."""

from __future__ import annotations

import json
import os
from typing import Any, Dict, List, Optional

import numpy as np

from . import _native

PARAMETERS = _native.PARAMETERS


def _param_rows(dicts: List[Dict[str, float]]) -> np.ndarray:
    out = np.full((len(dicts), len(PARAMETERS)), np.nan)
    for r, d in enumerate(dicts):
        for c, name in enumerate(PARAMETERS):
            v = d.get(name)
            if v is not None:
                out[r, c] = v
    return out


def _interval_rows(value: Any) -> Optional[np.ndarray]:
    """A (72, 2) array of [lo, hi] per parameter (NaN where there is none) from a mapping
    ``{name: [lo, hi]}``, a list of 72 pairs, or a list of ``{"name", "lo", "hi"}`` items."""
    out = np.full((len(PARAMETERS), 2), np.nan)
    if isinstance(value, dict):
        for c, name in enumerate(PARAMETERS):
            pair = value.get(name)
            if pair is not None:
                out[c] = [np.nan if x is None else x for x in pair][:2]
        return out
    if isinstance(value, list):
        if len(value) == len(PARAMETERS) and all(
            isinstance(p, (list, tuple)) or p is None for p in value
        ):
            for c, pair in enumerate(value):
                if pair is not None:
                    out[c] = [np.nan if x is None else x for x in pair][:2]
            return out
        if all(isinstance(p, dict) and "name" in p for p in value):
            for p in value:
                if p["name"] in PARAMETERS:
                    c = PARAMETERS.index(p["name"])
                    lo = p.get("lo", p.get("lower"))
                    hi = p.get("hi", p.get("upper"))
                    out[c] = [np.nan if lo is None else lo, np.nan if hi is None else hi]
            return out
    return None


_INTERVAL_KEYS = ("interval95", "intervals")


def _run_interval(run: Dict[str, Any]) -> Any:
    for key in _INTERVAL_KEYS:
        if run.get(key) is not None:
            return run[key]
    for nested in run.values():
        if isinstance(nested, dict):
            for key in _INTERVAL_KEYS:
                if nested.get(key) is not None:
                    return nested[key]
    return None


class Study:
    """The results of a calibration: one run per guess and method stage (PSI+LM gives a PSI
    run and a PSI+LM run per guess).

    Everything the Rust ``Study`` carries is in ``data`` (plain dicts and lists, as its JSON);
    the properties below are views of it as numpy arrays in ``PARAMETERS`` order. Fields that
    later versions add to the results appear in ``data`` and ``runs`` unchanged.
    """

    def __init__(self, data: Dict[str, Any], json_text: Optional[str] = None) -> None:
        self.data = data
        self._json = json_text

    @classmethod
    def from_json(cls, text: str) -> "Study":
        """A study from the JSON of the farm's results (or of ``to_json``)."""
        return cls(json.loads(text), text)

    def to_json(self) -> str:
        if self._json is None:
            self._json = json.dumps(self.data)
        return self._json

    # The job and its runs.
    @property
    def job(self) -> Dict[str, Any]:
        """The resolved job: name, method, metric, seed, truth, starts, bounds, settings."""
        return self.data["job"]

    @property
    def runs(self) -> List[Dict[str, Any]]:
        """Every run as a dict: method, guess, start, estimate, objective, evaluations,
        seconds, iterations, termination, trace, and whatever else the results carry."""
        return self.data["runs"]

    @property
    def methods(self) -> List[str]:
        """Each run's method (``psi``, ``psi+lm``, ``enkf``, ``enkf+lm``)."""
        return [r["method"] for r in self.runs]

    @property
    def guesses(self) -> np.ndarray:
        """Each run's guess index."""
        return np.array([r["guess"] for r in self.runs], dtype=np.int64)

    @property
    def estimates(self) -> np.ndarray:
        """(runs, 72): each run's estimate."""
        return _param_rows([r["estimate"] for r in self.runs])

    @property
    def starts(self) -> np.ndarray:
        """(runs, 72): each run's initial guess."""
        return _param_rows([r["start"] for r in self.runs])

    @property
    def objectives(self) -> np.ndarray:
        """Each run's objective (sum of squared residuals at its estimate; inf if none)."""
        return np.array(
            [np.inf if r["objective"] is None else r["objective"] for r in self.runs]
        )

    @property
    def evaluations(self) -> np.ndarray:
        """Forward runs of each run (earlier stages of its guess included)."""
        return np.array([r["evaluations"] for r in self.runs], dtype=np.int64)

    @property
    def intervals(self) -> Optional[np.ndarray]:
        """(runs, 72, 2): each run's 95% interval [lo, hi] per parameter (NaN for a parameter
        without one), when the results carry intervals; None otherwise."""
        found = [_run_interval(r) for r in self.runs]
        if all(v is None for v in found):
            return None
        rows = []
        for v in found:
            rows.append(
                _interval_rows(v) if v is not None else np.full((len(PARAMETERS), 2), np.nan)
            )
        if any(r is None for r in rows):
            return None
        return np.stack(rows)

    @property
    def truth(self) -> Optional[Dict[str, float]]:
        """The true parameters of a synthetic patient (None for measured targets)."""
        return self.job.get("truth")

    @property
    def free(self) -> List[str]:
        """The parameters calibrated."""
        return [PARAMETERS[i] for i in self.job["bounds"]["free"]]

    @property
    def bounds(self) -> np.ndarray:
        """(72, 2): each parameter's [lo, hi]."""
        b = self.job["bounds"]
        return np.column_stack([np.asarray(b["lo"], float), np.asarray(b["hi"], float)])

    @property
    def wall_seconds(self) -> float:
        return self.data["wall_seconds"]

    # Picking results.
    def final_runs(self) -> List[Dict[str, Any]]:
        """The runs of the job's own method (PSI+LM's, not the PSI stage before it)."""
        return [r for r in self.runs if r["method"] == self.job["method"]]

    def best(self, method: Optional[str] = None) -> Dict[str, Any]:
        """The run of ``method`` (default: the job's) with the smallest objective."""
        method = method or self.job["method"]
        runs = [r for r in self.runs if r["method"] == method]
        if not runs:
            raise KeyError(f"no run of method {method!r} (the study has {sorted(set(self.methods))})")
        return min(runs, key=lambda r: np.inf if r["objective"] is None else r["objective"])

    def estimate(self, guess: Optional[int] = None, method: Optional[str] = None) -> Dict[str, float]:
        """An estimate as a dict (what ``simulate`` takes): of ``guess`` and ``method``
        (default: the job's method), or the best one when ``guess`` is None."""
        method = method or self.job["method"]
        if guess is None:
            return dict(self.best(method)["estimate"])
        for r in self.runs:
            if r["guess"] == guess and r["method"] == method:
                return dict(r["estimate"])
        raise KeyError(f"no run of guess {guess} and method {method!r}")

    def relative_errors(self) -> Optional[np.ndarray]:
        """(runs, 72): (estimate − truth)/truth in %, when the truth is known."""
        truth = self.truth
        if truth is None:
            return None
        t = np.array([truth[n] for n in PARAMETERS])
        return (self.estimates - t) / t * 100.0

    def to_dataframe(self):  # -> pandas.DataFrame
        """One row per run: method, guess, objective, evaluations, seconds, iterations,
        termination, then the 72 estimates (and ``NAME_lo``/``NAME_hi`` of the intervals
        when there are any). Needs pandas."""
        try:
            import pandas as pd
        except ImportError as e:  # pragma: no cover - depends on the environment
            raise ImportError("Study.to_dataframe needs pandas: pip install pandas") from e
        cols = ["method", "guess", "objective", "evaluations", "seconds", "iterations", "termination"]
        rows = [{c: r.get(c) for c in cols} for r in self.runs]
        df = pd.DataFrame(rows, columns=cols)
        est = pd.DataFrame(self.estimates, columns=list(PARAMETERS))
        parts = [df, est]
        iv = self.intervals
        if iv is not None:
            parts.append(pd.DataFrame(iv[:, :, 0], columns=[f"{n}_lo" for n in PARAMETERS]))
            parts.append(pd.DataFrame(iv[:, :, 1], columns=[f"{n}_hi" for n in PARAMETERS]))
        return pd.concat(parts, axis=1)

    def save(self, out: "os.PathLike[str] | str") -> None:
        """Writes ``report.md``, ``results.json``, CSVs and SVG figures into ``out``, as
        ``fetalfarm run`` does."""
        _native.write_study_json(self.to_json(), os.fspath(out))

    def __len__(self) -> int:
        return len(self.runs)

    def __repr__(self) -> str:
        obj = self.objectives
        best = f"{np.min(obj):.3e}" if len(obj) else "–"
        return (
            f"<Study {self.job.get('name')!r}: {len(self.runs)} runs, "
            f"best objective {best}, {self.wall_seconds:.1f} s>"
        )
