"""fetalfarm from Python: the lumped model of the human fetal circulation (29 ODEs, 72
parameters, 59 tracings), its calibration (PSI, Levenberg–Marquardt, the Ensemble Kalman
Filter) and the fetalfarm job farm, built from the same Rust crates as the ``fetalfarm``
command line — no second implementation.

>>> import fetalfarm as ff
>>> run = ff.simulate(R_PLAC=6.8)             # dict of numpy arrays: t and 59 tracings
>>> study = ff.calibrate(case="C", guesses=1, psi_budget=401, lm_iterations=3)
>>> study.estimates.shape                     # (runs, 72)

See docs/PYTHON.md for a notebook-style walk-through.
"""

from __future__ import annotations

from typing import Any, Callable, Dict, Optional

from . import _native
from ._job import JobRequest, job_from_file, job_request
from ._native import (
    DEFAULT_CYCLES,
    DEFAULT_DT,
    KEY_PARAMETERS,
    PARAMETER_UNITS,
    PARAMETERS,
    TRACING_UNITS,
    TRACINGS,
    reference,
    simulate,
    simulate_batch,
)
from .client import Client
from .errors import (
    ConfigError,
    DivergedError,
    FarmError,
    FetalfarmError,
    JobError,
    ParameterError,
)
from .study import Study

__version__ = _native.__version__

__all__ = [
    "simulate",
    "simulate_batch",
    "reference",
    "calibrate",
    "job_request",
    "job_from_file",
    "JobRequest",
    "Study",
    "Client",
    "PARAMETERS",
    "TRACINGS",
    "KEY_PARAMETERS",
    "PARAMETER_UNITS",
    "TRACING_UNITS",
    "DEFAULT_CYCLES",
    "DEFAULT_DT",
    "FetalfarmError",
    "ParameterError",
    "ConfigError",
    "JobError",
    "DivergedError",
    "FarmError",
]


def calibrate(
    case: Optional[str] = None,
    targets: Any = None,
    method: str = "psi+lm",
    guesses: int = 3,
    seed: int = 1,
    *,
    progress: Optional[Callable[[Dict[str, Any]], Any]] = None,
    **job: Any,
) -> Study:
    """Calibrates the model here, on this machine's cores, with the same code as
    ``fetalfarm run`` and the farm (the same job and seed give bit-identical results).

    - ``case``: the observation set, ``"A"`` (all 59 tracings), ``"B"`` (15) or ``"C"`` (6).
    - ``targets``: measured tracings instead of a synthetic patient: a CSV path (the
      ``fetalfarm simulate`` format) or a dict ``{"t": times, name: series, …}`` such as
      ``simulate`` returns (with ``case``, only that case's tracings are fitted).
    - ``method``: ``"psi"``, ``"psi+lm"``, ``"enkf"`` or ``"enkf+lm"``; ``guesses``: initial
      guesses; ``seed``: the seed of every random draw.
    - ``**job``: any other field of a job file — ``truth`` (the synthetic patient: a dict of
      parameters or a parameter file; default the reference fetus), ``metric``
      (``"l2"``/``"fft"``), ``noise``, ``free`` (names to calibrate), ``bounds``
      (``{name: (lo, hi)}``), ``bounds_factor``, ``cycles``, ``dt``, ``threads``, ``name``,
      and the method settings as dicts ``psi={...}``, ``lm={...}``, ``enkf={...}`` or flat
      as ``psi_budget``, ``lm_iterations``, ``enkf_members``, ``enkf_cycles``.
    - ``progress``: called with a dict per PSI block, LM iteration and finished stage.

    The whole job is checked before any work starts: a bad field raises ``JobError`` naming
    it (``"case"``, ``"psi.budget"``, ``"bounds.R_PLAC"``, …). Runs without the GIL; Ctrl-C
    stops it at the next PSI block or LM iteration. Returns a ``Study``.
    """
    req = job_request(case, targets, method, guesses, seed, **job)
    text = _native.calibrate_json(req.spec_json(), req.truth_toml, req.targets_csv, progress)
    return Study.from_json(text)
