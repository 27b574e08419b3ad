"""Forward runs from Python against the `fetalfarm simulate` command line, bit for bit."""

from __future__ import annotations

import csv
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

import fetalfarm as ff
from conftest import growth_restricted, random_fetus


def cli_csv(fetalfarm_bin, tmp_path, *args) -> dict:
    out = tmp_path / "cli"
    subprocess.run(
        [str(fetalfarm_bin), "simulate", "--out", str(out), *args],
        check=True,
        capture_output=True,
    )
    with open(out / "tracings.csv", newline="") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], rows[1:]
    cols = np.array(body, dtype=object).T
    # float() reads the shortest round-trip decimal back to the exact double.
    return {name: np.array([float(x) for x in cols[i]]) for i, name in enumerate(header)}


def assert_bitwise(py: dict, cli: dict) -> None:
    assert list(py) == list(cli) == ["t", *ff.TRACINGS]
    for name in cli:
        a, b = py[name], cli[name]
        assert a.dtype == np.float64 and a.shape == b.shape, name
        diff = np.flatnonzero(a.view(np.uint64) != b.view(np.uint64))
        assert diff.size == 0, f"{name}: {diff.size} samples differ, first at {diff[:3]}"


def test_reference_matches_cli_bit_for_bit(fetalfarm_bin, tmp_path):
    # The default, the periodic orbit: one cycle of the periodic solver's 2.5e-4 s steps.
    py = ff.simulate()
    assert len(py["t"]) == round(0.43 / 2.5e-4)
    assert_bitwise(py, cli_csv(fetalfarm_bin, tmp_path))
    # The paper's run: its 20th cycle of 4e-4 s steps.
    paper = ff.simulate(solver="paper")
    assert len(paper["t"]) == round(0.43 / 4e-4)
    assert_bitwise(paper, cli_csv(fetalfarm_bin, tmp_path, "--solver", "paper"))


def test_growth_restricted_fetus_matches_cli_bit_for_bit(fetalfarm_bin, tmp_path):
    patient = growth_restricted()
    sets = [f"--set={k}={v!r}" for k, v in patient.items()]
    assert_bitwise(ff.simulate(**patient), cli_csv(fetalfarm_bin, tmp_path, *sets))


def test_parameter_file_all_cycles_and_heun_match_cli(fetalfarm_bin, tmp_path):
    patient = random_fetus(7)
    path = tmp_path / "patient.toml"
    path.write_text("[parameters]\n" + "".join(f"{k} = {v!r}\n" for k, v in patient.items()))
    py = ff.simulate(str(path), cycles=3, dt=2e-4, solver="paper", integrator="heun",
                     all_cycles=True, K_DV=0.002)
    cli = cli_csv(
        fetalfarm_bin, tmp_path, "--solver", "paper", "--params", str(path), "--cycles", "3",
        "--dt", "2e-4",
        "--integrator", "heun", "--all-cycles", "--set", "K_DV=0.002",
    )
    assert len(py["t"]) == 3 * round(0.43 / 2e-4)
    assert_bitwise(py, cli)
    # The same run from a dict and from the 72 values in PARAMETERS order.
    values = [patient[n] for n in ff.PARAMETERS]
    for params in (patient, values, np.array(values)):
        again = ff.simulate(params, cycles=3, dt=2e-4, solver="paper", integrator="heun",
                            all_cycles=True, K_DV=0.002)
        assert_bitwise(again, cli)


def test_heart_rate_runs_at_its_period_and_matches_cli(fetalfarm_bin, tmp_path):
    patient = growth_restricted()
    sets = [f"--set={k}={v!r}" for k, v in patient.items()]
    py = ff.simulate(heart_rate=150, **patient)
    # 0.4 s at 150 bpm: 1600 steps of 0.25 ms, against the model's own 1720 (0.43 s).
    assert len(py["t"]) == 1600
    assert len(ff.simulate(**patient)["t"]) == 1720
    assert_bitwise(py, cli_csv(fetalfarm_bin, tmp_path, "--heart-rate", "150", *sets))
    # The batch runs at the same rate, bit for bit.
    (again,) = ff.simulate_batch([patient], heart_rate=150)
    assert_bitwise(again, py)
    # 120 bpm: 0.5 s, 2000 steps; the paper's 4e-4 s steps: 1250.
    slow = ff.simulate(heart_rate=120, **patient)
    assert len(slow["t"]) == 2000
    assert len(ff.simulate(heart_rate=120, solver="paper", **patient)["t"]) == 1250


def test_batch_is_bit_identical_to_single_runs():
    # Five sets: one full SIMD batch of four and a lone run; two threads.
    sets = [None, growth_restricted(), random_fetus(1), random_fetus(2), {"R_PLAC": 5.0}]
    batch = ff.simulate_batch(sets, threads=2)
    assert len(batch) == len(sets)
    for params, got in zip(sets, batch):
        assert_bitwise(got, ff.simulate(params))
    # Placental resistance changes what it should: umbilical flow falls when it is raised.
    assert batch[1]["Q_AOM"].mean() < batch[0]["Q_AOM"].mean()


def test_names_and_reference():
    assert len(ff.PARAMETERS) == 72 and len(set(ff.PARAMETERS)) == 72
    assert len(ff.TRACINGS) == 59 and len(set(ff.TRACINGS)) == 59
    ref = ff.reference()
    assert list(ref) == list(ff.PARAMETERS)
    assert all(v > 0 for v in ref.values())
    assert set(ff.KEY_PARAMETERS) <= set(ff.PARAMETERS) and len(ff.KEY_PARAMETERS) == 12
    assert set(ff.PARAMETER_UNITS) == set(ff.PARAMETERS)
    assert set(ff.TRACING_UNITS) == set(ff.TRACINGS)


@pytest.mark.parametrize(
    "call, error, field",
    [
        (lambda: ff.simulate(R_FOO=1.0), ff.ParameterError, "R_FOO"),
        (lambda: ff.simulate(R_PLAC=-1.0), ff.ParameterError, "R_PLAC"),
        (lambda: ff.simulate({"C_BR": float("nan")}), ff.ParameterError, "C_BR"),
        (lambda: ff.simulate({"C_BR": "a lot"}), ff.ParameterError, "C_BR"),
        (lambda: ff.simulate([1.0] * 71), ff.ParameterError, "params"),
        (lambda: ff.simulate("/nonexistent/patient.toml"), ff.ParameterError, "params"),
        (lambda: ff.simulate(dt=3e-4), ff.ConfigError, "dt"),
        (lambda: ff.simulate(cycles=0, solver="paper"), ff.ConfigError, "cycles"),
        (lambda: ff.simulate(cycles=-2, solver="paper"), ff.ConfigError, "cycles"),
        # A cycle count is the paper solver's, and the default is the periodic one.
        (lambda: ff.simulate(cycles=5), ff.ConfigError, "cycles"),
        (lambda: ff.simulate(all_cycles=True), ff.ConfigError, "all_cycles"),
        (lambda: ff.simulate(solver="steady"), ff.ConfigError, "solver"),
        (lambda: ff.simulate(integrator="rk45"), ff.ConfigError, "integrator"),
        (lambda: ff.simulate(heart_rate=300), ff.ConfigError, "heart_rate"),
        (lambda: ff.simulate_batch([None], heart_rate=float("nan")), ff.ConfigError, "heart_rate"),
        (lambda: ff.simulate_batch([None, {"K_DV": -1}]), ff.ParameterError, "params[1].K_DV"),
        (lambda: ff.simulate_batch([None], threads=0), ff.ConfigError, "threads"),
    ],
)
def test_bad_input_is_refused_naming_the_field(call, error, field):
    with pytest.raises(error) as e:
        call()
    assert e.value.field == field
    assert isinstance(e.value, ValueError)


def test_divergence_is_an_exception_naming_the_variable():
    bad = {"C_AA": 1e-7}
    with pytest.raises(ff.DivergedError) as e:
        ff.simulate(bad)
    assert e.value.variable in ff.TRACINGS and e.value.field == e.value.variable
    assert e.value.step >= 0 and e.value.time > 0
    runs = ff.simulate_batch([None, bad], errors="none")
    assert runs[1] is None and runs[0] is not None
    with pytest.raises(ff.DivergedError, match=r"params\[1\]"):
        ff.simulate_batch([None, bad])


def test_runs_release_the_gil():
    # With forced thread switches off, this thread can run Python while the other one is
    # inside `simulate_batch` only if the batch has let go of the GIL.
    state = {"in_call": False, "seen": False}
    started = threading.Event()

    def work():
        started.set()
        state["in_call"] = True
        ff.simulate_batch([random_fetus(s) for s in range(32)], threads=1)
        state["in_call"] = False

    old = sys.getswitchinterval()
    sys.setswitchinterval(100.0)
    try:
        t = threading.Thread(target=work)
        t.start()
        started.wait()
        while t.is_alive():
            if state["in_call"]:
                state["seen"] = True
                break
            time.sleep(0)
        t.join()
    finally:
        sys.setswitchinterval(old)
    assert state["seen"]
