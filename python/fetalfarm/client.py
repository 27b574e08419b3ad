"""The farm from Python: submit jobs to a coordinator, follow them, fetch their results."""

from __future__ import annotations

import os
import sys
from typing import Any, Callable, Dict, List, Optional

from . import _native
from ._job import as_request
from .errors import FarmError
from .study import Study


class Client:
    """A connection to a fetalfarm coordinator (``fetalfarm serve``), over the same gRPC API
    and the same Rust client as ``fetalfarm submit``/``watch``/``results``.

    ``url`` is ``http://host:port`` or ``https://host:port`` (``ca``: a PEM file to trust);
    ``token`` is the client token (default: ``$FETALFARM_CLIENT_TOKEN``, or the file named
    by ``$FETALFARM_CLIENT_TOKEN_FILE``; none for a coordinator without tokens).
    """

    def __init__(
        self,
        url: str = "http://127.0.0.1:7070",
        token: Optional[str] = None,
        *,
        ca: "Optional[os.PathLike[str] | str]" = None,
    ) -> None:
        if token is None:
            token = os.environ.get("FETALFARM_CLIENT_TOKEN")
            path = os.environ.get("FETALFARM_CLIENT_TOKEN_FILE")
            # Set but empty is a mistake, as for the fetalfarm commands, not "no token".
            for var, value in (("FETALFARM_CLIENT_TOKEN", token), ("FETALFARM_CLIENT_TOKEN_FILE", path)):
                if value is not None and not value.strip():
                    raise ValueError(f"{var} is set but empty: give it a token, or unset it")
            if token is None and path:
                with open(path, encoding="utf-8") as f:
                    token = f.read().strip()
        ca_pem = None
        if ca is not None:
            with open(ca, "rb") as f:
                ca_pem = f.read()
        self._native = _native.NativeClient(url, token, ca_pem)

    @property
    def url(self) -> str:
        return self._native.url

    def submit(self, job: Any = None, **fields: Any) -> str:
        """Submits a job; returns its id. ``job`` is a dict of the fields ``calibrate``
        takes (``case``, ``targets``, ``method``, ``guesses``, ``seed``, ``truth``,
        ``free``, ``bounds``, ``psi``, ``lm``, …, with ``calibrate``'s defaults), a
        ``JobRequest``, or the path of a job file (TOML); keyword fields are added to a dict.
        The coordinator checks the whole job first: a refused one raises ``JobError`` naming
        the field."""
        req = as_request(job, fields)
        return self._native.submit(req.spec_json(), req.truth_toml, req.targets_csv)

    def watch(
        self,
        job_id: str,
        on_event: Optional[Callable[[Dict[str, Any]], Any]] = None,
        *,
        progress: bool = False,
    ) -> Dict[str, Any]:
        """Follows a job until it ends; returns its final status (``state`` is ``done``,
        ``failed`` or ``cancelled``; ``error`` says why it did not finish).

        ``on_event`` gets each event as a dict (``status``, and for a stage ``guess``,
        ``method``, ``fraction``, ``best``, ``finished``); ``progress=True`` prints a line
        per finished stage to stderr. Ctrl-C stops watching (not the job)."""
        callback = on_event
        if progress:

            def callback(ev: Dict[str, Any]) -> None:
                if ev.get("finished"):
                    print(
                        f"guess {ev['guess']:>3} {ev['method']:<7} objective {ev['best']:.3e}",
                        file=sys.stderr,
                    )
                if on_event is not None:
                    on_event(ev)

        return self._native.watch(job_id, callback)

    def status(self, job_id: str) -> Dict[str, Any]:
        """A job's status now."""
        return self._native.status(job_id)

    def results(self, job_id: str, out: "Optional[os.PathLike[str] | str]" = None) -> Study:
        """A finished job's results; with ``out``, also writes ``report.md``,
        ``results.json``, CSVs and figures there (as ``fetalfarm results --out``)."""
        study = Study.from_json(self._native.results(job_id))
        if out is not None:
            study.save(out)
        return study

    def cancel(self, job_id: str) -> Dict[str, Any]:
        """Cancels a job; returns its status."""
        return self._native.cancel(job_id)

    def jobs(self) -> List[Dict[str, Any]]:
        """Every job the coordinator keeps, as status dicts."""
        return self._native.jobs()

    def run(self, job: Any = None, *, progress: bool = False, **fields: Any) -> Study:
        """Submits a job, waits for it and returns its results; raises ``FarmError`` if it
        fails or is cancelled."""
        job_id = self.submit(job, **fields)
        status = self.watch(job_id, progress=progress)
        if status["state"] != "done":
            raise FarmError(f"job {job_id} ended {status['state']}: {status.get('error')}")
        return self.results(job_id)

    def __repr__(self) -> str:
        return f"Client({self.url!r})"
