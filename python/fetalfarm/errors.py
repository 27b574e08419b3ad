"""The exceptions fetalfarm raises. Each names the field at fault in ``field`` when there is one
(a parameter name such as ``"R_PLAC"``, a job field such as ``"psi.budget"``, ``"dt"``)."""

from __future__ import annotations

from typing import Optional

__all__ = [
    "FetalfarmError",
    "ParameterError",
    "ConfigError",
    "JobError",
    "DivergedError",
    "FarmError",
]


class FetalfarmError(Exception):
    """Base class of fetalfarm's errors."""

    field: Optional[str]

    def __init__(self, message: str, field: Optional[str] = None) -> None:
        super().__init__(message)
        self.field = field


class ParameterError(FetalfarmError, ValueError):
    """A parameter name, value or file refused; ``field`` is the parameter (``"R_PLAC"``,
    ``"truth.C_BR"``, ``"params[3].K_DV"``) or ``"params"``."""


class ConfigError(FetalfarmError, ValueError):
    """Run settings refused; ``field`` is ``"cycles"``, ``"dt"``, ``"integrator"``, …"""


class JobError(FetalfarmError, ValueError):
    """A calibration job refused before any work started; ``field`` is the job field
    (``"case"``, ``"method"``, ``"psi.budget"``, ``"bounds.R_PLAC"``, ``"targets"``, …)."""


class DivergedError(FetalfarmError, ArithmeticError):
    """A forward run left the physiological bounds: ``step``, ``time`` (s), ``variable``
    (also in ``field``) and ``value`` say where."""

    step: int
    time: float
    variable: str
    value: float


class FarmError(FetalfarmError, RuntimeError):
    """The coordinator could not be reached or refused a request (``code`` is the gRPC
    status code's name when there is one)."""

    code: Optional[str] = None
