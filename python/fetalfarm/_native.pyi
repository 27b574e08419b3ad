"""Type stubs of the compiled module ``fetalfarm._native`` (use it through ``fetalfarm``)."""

import os
from typing import Any, Callable, Dict, List, Literal, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import numpy.typing as npt

Params = Union[None, Mapping[str, float], Sequence[float], npt.NDArray[np.float64], str, os.PathLike[str]]
Tracings = Dict[str, npt.NDArray[np.float64]]

__version__: str
PARAMETERS: Tuple[str, ...]
TRACINGS: Tuple[str, ...]
KEY_PARAMETERS: Tuple[str, ...]
PARAMETER_UNITS: Dict[str, str]
TRACING_UNITS: Dict[str, str]
DEFAULT_CYCLES: int
DEFAULT_DT: float

def simulate(
    params: Params = None,
    cycles: Optional[int] = None,
    dt: Optional[float] = None,
    *,
    solver: Literal["periodic", "paper"] = "periodic",
    integrator: Optional[Literal["euler", "heun", "rk4"]] = None,
    all_cycles: bool = False,
    heart_rate: Optional[float] = None,
    **overrides: float,
) -> Tracings:
    """One forward run: ``t`` and the 59 tracings as float64 arrays (bit-identical to
    ``fetalfarm simulate``'s CSV). ``solver="periodic"`` (default): the periodic orbit;
    ``"paper"``: ``cycles`` (20) cycles of ``integrator`` (euler) at ``dt`` (4e-4). ``heart_rate`` (bpm) runs the model at the period
    60/heart_rate with the activation timings scaled. Releases the GIL."""

def simulate_batch(
    params_list: Sequence[Params],
    cycles: Optional[int] = None,
    dt: Optional[float] = None,
    *,
    solver: Literal["periodic", "paper"] = "periodic",
    integrator: Optional[Literal["euler", "heun", "rk4"]] = None,
    all_cycles: bool = False,
    heart_rate: Optional[float] = None,
    threads: Optional[int] = None,
    errors: Literal["raise", "none"] = "raise",
) -> List[Optional[Tracings]]:
    """Many forward runs in SIMD lanes on all threads, without the GIL."""

def reference() -> Dict[str, float]:
    """The 72 parameters of the reference fetus."""

def params_toml(params: Params, field: str = "") -> str: ...
def targets_csv(tracings: Mapping[str, Sequence[float]]) -> str: ...
def spec_toml(spec_json: str) -> str: ...
def job_file_json(path: Union[str, os.PathLike[str]]) -> str: ...
def calibrate_json(
    spec_json: str,
    truth_toml: Optional[str] = None,
    targets_csv: Optional[str] = None,
    progress: Optional[Callable[[Dict[str, Any]], Any]] = None,
) -> str: ...
def write_study_json(study_json: str, out: Union[str, os.PathLike[str]]) -> None: ...

class NativeClient:
    def __init__(self, url: str, token: Optional[str] = None, ca: Optional[bytes] = None) -> None: ...
    @property
    def url(self) -> str: ...
    def submit(
        self, spec_json: str, truth_toml: Optional[str] = None, targets_csv: Optional[str] = None
    ) -> str: ...
    def watch(
        self, job_id: str, on_event: Optional[Callable[[Dict[str, Any]], Any]] = None
    ) -> Dict[str, Any]: ...
    def status(self, job_id: str) -> Dict[str, Any]: ...
    def results(self, job_id: str) -> str: ...
    def cancel(self, job_id: str) -> Dict[str, Any]: ...
    def jobs(self) -> List[Dict[str, Any]]: ...
