"""The farm from Python: a coordinator (`fetalfarm serve`) and a worker started here on
127.0.0.1, driven through `fetalfarm.Client`."""

from __future__ import annotations

import os
import re
import secrets
import subprocess
import time

import numpy as np
import pytest

import fetalfarm as ff
from conftest import growth_restricted

JOB = dict(
    case="C",
    guesses=2,
    seed=5,
    truth=growth_restricted(),
    free=["R_PLAC", "C_PLAC", "R_BR", "E_sysL"],
    psi={"block": 60, "budget": 241},
    lm_iterations=4,
)


def _wait_for_address(proc: subprocess.Popen, log_path, deadline: float) -> str:
    while time.monotonic() < deadline:
        m = re.search(r"fetalfarm coordinator on (\S+)", log_path.read_text())
        if m:
            return m.group(1)
        if proc.poll() is not None:
            raise RuntimeError(f"the coordinator exited: {log_path.read_text()}")
        time.sleep(0.05)
    raise RuntimeError(f"the coordinator did not start: {log_path.read_text()}")


@pytest.fixture(scope="module")
def farm(tmp_path_factory, fetalfarm_bin, worker_bin):
    """A coordinator on a free loopback port and one worker; yields (url, client token)."""
    d = tmp_path_factory.mktemp("farm")
    client_token, worker_token = secrets.token_hex(16), secrets.token_hex(16)
    env = {
        **os.environ,
        "FETALFARM_CLIENT_TOKEN": client_token,
        "FETALFARM_WORKER_TOKEN": worker_token,
        "RUST_LOG": "warn",
    }
    log = d / "coordinator.log"
    with open(log, "w") as out:
        coord = subprocess.Popen(
            [str(fetalfarm_bin), "serve", "--listen", "127.0.0.1:0", "--db", str(d / "farm.db"),
             "--lease-ttl", "5", "--no-worker-grace", "30"],
            stdout=out, stderr=subprocess.STDOUT, env=env,
        )
    procs = [coord]
    try:
        addr = _wait_for_address(coord, log, time.monotonic() + 30)
        url = f"http://{addr}"
        with open(d / "worker.log", "w") as out:
            procs.append(subprocess.Popen(
                [str(worker_bin), "--coordinator", url, "--slots", "1", "--threads", "2",
                 "--name", "pytest"],
                stdout=out, stderr=subprocess.STDOUT, env=env,
            ))
        yield url, client_token
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in reversed(procs):
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def _without_seconds(run: dict) -> dict:
    return {k: v for k, v in run.items() if k != "seconds"}


def test_a_job_on_the_farm_matches_the_local_calibration(farm, tmp_path):
    url, token = farm
    client = ff.Client(url, token)
    job_id = client.submit(JOB)
    events = []
    status = client.watch(job_id, on_event=events.append)
    assert status["state"] == "done", status
    assert status["stages_done"] == status["stages_total"] == 4
    assert any(e.get("finished") for e in events)
    remote = client.results(job_id, out=tmp_path / "out")
    assert (tmp_path / "out" / "report.md").exists()

    local = ff.calibrate(**JOB)
    assert [(r["guess"], r["method"]) for r in remote.runs] == [
        (0, "psi"), (0, "psi+lm"), (1, "psi"), (1, "psi+lm")
    ]
    assert [_without_seconds(r) for r in remote.runs] == [_without_seconds(r) for r in local.runs]
    # Bit for bit, not merely equal as decimals.
    assert remote.estimates.tobytes() == local.estimates.tobytes()
    assert remote.objectives.tobytes() == local.objectives.tobytes()
    assert remote.job == local.job
    assert np.all(np.isfinite(remote.estimates))

    assert client.status(job_id)["state"] == "done"
    assert job_id in [j["job_id"] for j in client.jobs()]


def test_a_job_file_and_keyword_fields_submit_the_same_job(farm, tmp_path):
    url, token = farm
    client = ff.Client(url, token)
    patient = tmp_path / "patient.toml"
    patient.write_text("[parameters]\nR_PLAC = 6.0\n")
    (tmp_path / "job.toml").write_text(
        'case = "C"\nmethod = "psi"\nguesses = 1\nseed = 2\ntruth = "patient.toml"\n'
        'free = ["R_PLAC"]\n[psi]\nblock = 20\nbudget = 61\n'
    )
    a = client.run(tmp_path / "job.toml")
    b = client.run(case="C", method="psi", guesses=1, seed=2, truth=str(patient),
                   free=["R_PLAC"], psi={"block": 20, "budget": 61})
    assert [_without_seconds(r) for r in a.runs] == [_without_seconds(r) for r in b.runs]
    assert a.truth["R_PLAC"] == 6.0


def test_the_coordinator_refuses_a_bad_job_naming_the_field(farm):
    url, token = farm
    client = ff.Client(url, token)
    with pytest.raises(ff.JobError) as e:
        client.submit(case="C", psi={"block": 50, "budget": 10})
    assert e.value.field == "psi.budget"
    with pytest.raises(ff.JobError) as e:
        client.submit(case="Z")
    assert e.value.field == "case"


def test_a_wrong_token_or_no_coordinator_is_a_farm_error(farm):
    url, _ = farm
    with pytest.raises(ff.FarmError) as e:
        ff.Client(url, "not-the-token").submit(case="C", guesses=1)
    assert e.value.code == "Unauthenticated"
    with pytest.raises(ff.FarmError):
        ff.Client("http://127.0.0.1:1", "x")
    with pytest.raises(ff.FarmError):
        ff.Client(url, token="x").results("no-such-job")


def test_files_travel_as_content_and_a_path_alone_is_refused(farm, tmp_path):
    """The coordinator opens no file a job names: the client reads and ships each one (an
    empty one is refused here, naming it), and a spec naming a file without its content is
    refused by the coordinator, naming the field, however it was sent."""
    url, token = farm
    client = ff.Client(url, token)
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    with pytest.raises(ff.JobError) as e:
        client.submit(case="C", targets=str(empty))
    assert e.value.field == "targets"
    assert "empty.csv is empty" in str(e.value)
    # A recording's file is shipped as its content; a missing one is refused by name.
    with pytest.raises(ff.JobError) as e:
        client.submit(recording=[{"tracing": "Q_PLAC", "unit": "ml/s",
                                  "file": str(tmp_path / "missing.csv")}])
    assert e.value.field == "recording[0].file"
    # Bypassing the client's reading: the coordinator refuses the bare path.
    secret = tmp_path / "secret.toml"
    secret.write_text("[parameters]\nR_PLAC = 6.0 # canary-41c7\n")
    for field in ("truth", "targets"):
        spec = f'{{"case": "C", "guesses": 1, "{field}": "{secret}"}}'
        with pytest.raises(ff.JobError) as e:
            client._native.submit(spec, None, None)
        assert e.value.field == field
        assert "did not come with the job" in str(e.value)
        assert "canary-41c7" not in str(e.value)
