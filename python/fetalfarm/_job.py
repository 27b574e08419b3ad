"""Building a job spec (the fields of a ``fetalfarm run --job FILE.toml`` file) from keyword
arguments, with the patient and the measured tracings carried as text."""

from __future__ import annotations

import json
import os
from typing import Any, Dict, Mapping, Optional

from . import _native
from .errors import JobError

# Flat spellings of nested fields, as the command line's flags have them.
_ALIASES = {
    "psi_budget": ("psi", "budget"),
    "lm_iterations": ("lm", "max_iterations"),
    "enkf_members": ("enkf", "members"),
    "enkf_cycles": ("enkf", "cycles"),
}
_SECTIONS = ("psi", "lm", "enkf")


class JobRequest:
    """A job ready to run here or to submit: the spec's fields and the contents of the files
    it names (the synthetic patient's parameter file, the measured tracings' CSV)."""

    __slots__ = ("spec", "truth_toml", "targets_csv")

    def __init__(
        self, spec: Dict[str, Any], truth_toml: Optional[str], targets_csv: Optional[str]
    ) -> None:
        self.spec = spec
        self.truth_toml = truth_toml
        self.targets_csv = targets_csv

    def spec_json(self) -> str:
        try:
            return json.dumps(self.spec, allow_nan=False)
        except (TypeError, ValueError) as e:
            raise JobError(f"job field `job`: cannot be written as a job: {e}", "job") from None

    def toml(self) -> str:
        """The spec as a job file (TOML), as the coordinator receives it."""
        return _native.spec_toml(self.spec_json())

    def __repr__(self) -> str:
        return f"JobRequest({self.spec!r})"


# The coordinator's caps on what a job ships (shared/src/limits.rs): a file is read here,
# on the submitter's machine, and never more than its cap (so that `/dev/zero` is an error).
_MAX_TRUTH_BYTES = 64 << 10
_MAX_TARGETS_BYTES = 16 << 20


def _read(path: Any, field: str) -> str:
    """The text of a file the job names, read here: the coordinator opens no file a job
    names, so every file travels as content. An empty, oversized or unreadable file is
    refused, naming the field and the file."""
    cap = _MAX_TRUTH_BYTES if field == "truth" else _MAX_TARGETS_BYTES
    shown = os.fspath(path)
    try:
        with open(path, "rb") as f:
            data = f.read(cap + 1)
    except OSError as e:
        raise JobError(f"job field `{field}`: cannot read {shown}: {e}", field) from None
    if len(data) > cap:
        raise JobError(
            f"job field `{field}`: {shown} is larger than the cap of {cap} bytes", field
        )
    if not data.strip():
        raise JobError(f"job field `{field}`: {shown} is empty", field)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise JobError(f"job field `{field}`: {shown} is not UTF-8 text: {e}", field) from None


def _ship_recordings(spec: Dict[str, Any]) -> None:
    """Puts each ``[[recording]]``'s file into the spec as its ``content``."""
    recordings = spec.get("recording")
    if not isinstance(recordings, list):
        return
    for k, r in enumerate(recordings):
        if isinstance(r, dict) and r.get("content") is None and r.get("file") is not None:
            r["content"] = _read(r["file"], f"recording[{k}].file")


def _is_path(v: Any) -> bool:
    return isinstance(v, (str, os.PathLike))


def _plain(v: Any) -> Any:
    """numpy scalars and arrays as plain Python values (for JSON)."""
    if hasattr(v, "tolist"):
        return v.tolist()
    if isinstance(v, Mapping):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v


def job_request(
    case: Optional[str] = None,
    targets: Any = None,
    method: str = "psi+lm",
    guesses: int = 3,
    seed: int = 1,
    **fields: Any,
) -> JobRequest:
    """The job of ``calibrate``'s and ``Client.submit``'s arguments; see ``calibrate``."""
    spec: Dict[str, Any] = {"method": method, "guesses": guesses, "seed": seed}
    if case is not None:
        spec["case"] = case
    truth_toml: Optional[str] = None
    targets_csv: Optional[str] = None
    if targets is not None:
        if _is_path(targets):
            targets_csv = _read(targets, "targets")
            spec["targets"] = os.fspath(targets)
        else:
            targets_csv = _native.targets_csv(targets)
    truth = fields.pop("truth", None)
    if truth is not None:
        if _is_path(truth):
            truth_toml = _read(truth, "truth")
            spec["truth"] = os.fspath(truth)
        else:
            truth_toml = _native.params_toml(truth, "truth")
    for key, value in fields.items():
        value = _plain(value)
        if key in _ALIASES:
            section, name = _ALIASES[key]
            spec.setdefault(section, {})[name] = value
        elif key in _SECTIONS and isinstance(value, Mapping):
            spec.setdefault(key, {}).update(value)
        else:
            spec[key] = value
    _ship_recordings(spec)
    return JobRequest(spec, truth_toml, targets_csv)


def job_from_file(path: Any) -> JobRequest:
    """The job of a job file (TOML, as for ``fetalfarm run --job``), its ``truth`` and
    ``targets`` files read (relative to the file's folder)."""
    spec = json.loads(_native.job_file_json(os.fspath(path)))
    truth = _read(spec["truth"], "truth") if spec.get("truth") else None
    targets = _read(spec["targets"], "targets") if spec.get("targets") else None
    _ship_recordings(spec)
    return JobRequest(spec, truth, targets)


def as_request(job: Any, fields: Dict[str, Any]) -> JobRequest:
    """A ``JobRequest`` from a request, a job file's path or a dict of fields (plus keyword
    fields)."""
    if isinstance(job, JobRequest):
        if fields:
            raise TypeError("give either a JobRequest or keyword fields, not both")
        return job
    if job is not None and _is_path(job):
        if fields:
            raise TypeError("give either a job file or keyword fields, not both")
        return job_from_file(job)
    merged: Dict[str, Any] = dict(job or {})
    merged.update(fields)
    return job_request(**merged)
