"""Calibration from Python: the same study runner as `fetalfarm run`, kept cheap here."""

from __future__ import annotations

import json

import numpy as np
import pytest

import fetalfarm as ff
from conftest import growth_restricted

# A small budget: PSI with two blocks, then two LM iterations on all 72 parameters.
CHEAP = dict(psi={"block": 100, "budget": 201}, lm_iterations=2)


def test_case_c_one_guess_gives_finite_estimates_within_the_bounds(gr_fetus):
    study = ff.calibrate(case="C", guesses=1, truth=gr_fetus, **CHEAP)
    assert study.methods == ["psi", "psi+lm"]
    assert study.estimates.shape == (2, 72) and study.starts.shape == (2, 72)
    assert np.all(np.isfinite(study.estimates))
    assert np.all(np.isfinite(study.objectives))
    lo, hi = study.bounds[:, 0], study.bounds[:, 1]
    assert np.all((study.estimates >= lo) & (study.estimates <= hi))
    # LM starts from PSI's best and does not make it worse; PSI does not worsen its start.
    psi, lm = study.runs
    assert lm["objective"] <= psi["objective"] <= psi["trace"][0]
    assert np.array_equal(study.starts[0], study.starts[1])
    assert study.truth == {**ff.reference(), **gr_fetus}
    assert study.free == list(ff.PARAMETERS)
    observed = study.job["objective"]["targets"]["observed"]
    assert [ff.TRACINGS[i] for i in observed] == sorted(
        ("Q_AA", "Q_ADUC", "Q_APOL", "p_UV", "Q_MITR", "Q_TRIC"), key=ff.TRACINGS.index
    )


def test_measured_targets_recover_the_placenta():
    # A fetus whose placenta alone is abnormal, seen through its tracings as a dict (what
    # simulate returns), fitted over case C's six tracings with the two placental parameters
    # free and the guess drawn around the reference fetus.
    patient = {k: v for k, v in growth_restricted().items() if k in ("R_PLAC", "C_PLAC")}
    measured = ff.simulate(**patient)
    study = ff.calibrate(
        case="C", targets=measured, guesses=1, seed=4, free=["R_PLAC", "C_PLAC"],
        psi={"block": 60, "budget": 241}, lm_iterations=8, threads=2,
    )
    assert study.truth is None
    best = study.estimate()
    for name in ("R_PLAC", "C_PLAC"):
        assert best[name] == pytest.approx(patient[name], rel=1e-3), name
    fixed = [n for n in ff.PARAMETERS if n not in ("R_PLAC", "C_PLAC")]
    # The others stay at the reference fetus (up to the methods' log/exp round trip).
    ref = ff.reference()
    assert all(best[n] == pytest.approx(ref[n], rel=1e-12) for n in fixed)


def test_same_job_same_seed_bit_identical_on_any_threads():
    job = dict(case="C", guesses=2, seed=9, free=["R_PLAC", "R_BR", "E_sysL"],
               psi={"block": 40, "budget": 121}, lm_iterations=3)
    a = ff.calibrate(threads=1, **job)
    b = ff.calibrate(threads=2, **job)
    assert len(a) == len(b) == 4
    for x, y in zip(a.runs, b.runs):
        assert {k: v for k, v in x.items() if k != "seconds"} == {
            k: v for k, v in y.items() if k != "seconds"
        }
    assert a.estimates.tobytes() == b.estimates.tobytes()


@pytest.mark.parametrize(
    "fields, error, field",
    [
        (dict(case="D"), ff.JobError, "case"),
        (dict(case="C", method="newton"), ff.JobError, "method"),
        (dict(case="C", guesses=0), ff.JobError, "guesses"),
        (dict(case="C", guesses="three"), ff.JobError, "guesses"),
        (dict(case="C", psi={"budget": 10}), ff.JobError, "psi.budget"),
        (dict(case="C", psi={"bogus": 1}), ff.JobError, "psi.bogus"),
        (dict(case="C", lm_iterations=-1), ff.JobError, "lm.max_iterations"),
        (dict(case="C", colour="red"), ff.JobError, "colour"),
        (dict(case="C", bounds={"R_FOO": [1, 2]}), ff.JobError, "bounds.R_FOO"),
        (dict(case="C", bounds={"R_PLAC": [2, 1]}), ff.JobError, "bounds.R_PLAC"),
        (dict(case="C", free=["R_PLAC", "X"]), ff.JobError, "free"),
        (dict(case="C", dt=3e-4), ff.JobError, "dt"),
        (dict(case="C", truth={"R_PLAC": -1}), ff.ParameterError, "truth.R_PLAC"),
        (dict(case="C", targets="/nonexistent.csv"), ff.JobError, "targets"),
        (dict(case="C", targets={"t": [0.0, 1.0], "Q_XX": [1.0, 2.0]}), ff.JobError, "targets"),
        (dict(), ff.JobError, "case"),
    ],
)
def test_bad_jobs_are_refused_naming_the_field(fields, error, field):
    with pytest.raises(error) as e:
        ff.calibrate(**fields)
    assert e.value.field == field, str(e.value)


def test_progress_events_and_an_exception_stops_the_study():
    events = []
    study = ff.calibrate(case="C", guesses=1, free=["R_PLAC"], psi={"block": 20, "budget": 61},
                         lm_iterations=2, progress=events.append)
    finished = [e for e in events if e["finished"]]
    assert [e["method"] for e in finished] == ["psi", "psi+lm"]
    assert finished[-1]["best"] == study.runs[-1]["objective"]
    assert any(e["method"] == "psi" and not e["finished"] for e in events)

    class Stop(Exception):
        pass

    def stop(event):
        raise Stop()

    with pytest.raises(Stop):
        ff.calibrate(case="C", guesses=3, psi={"block": 20, "budget": 61}, progress=stop)


def test_study_views_save_and_json(tmp_path):
    study = ff.calibrate(case="C", guesses=2, free=["R_PLAC", "C_PLAC"], psi={"block": 20, "budget": 61},
                         lm_iterations=2, truth=growth_restricted())
    assert list(study.guesses) == [0, 0, 1, 1]
    assert study.final_runs() == [study.runs[1], study.runs[3]]
    assert study.best()["objective"] == min(study.runs[1]["objective"], study.runs[3]["objective"])
    err = study.relative_errors()
    assert err.shape == (4, 72) and np.all(np.abs(err[:, ff.PARAMETERS.index("R_BR")]) < 1e-10)
    assert study.intervals is None or study.intervals.shape == (4, 72, 2)
    study.save(tmp_path / "out")
    results = json.loads((tmp_path / "out" / "results.json").read_text())
    assert [r["objective"] for r in results["runs"]] == list(study.objectives)
    assert (tmp_path / "out" / "report.md").exists()
    again = ff.Study.from_json(study.to_json())
    assert again.runs == study.runs


def test_to_dataframe():
    pd = pytest.importorskip("pandas")
    study = ff.calibrate(case="C", guesses=1, free=["R_PLAC"], psi={"block": 20, "budget": 61}, lm_iterations=1)
    df = study.to_dataframe()
    assert isinstance(df, pd.DataFrame)
    assert list(df["method"]) == ["psi", "psi+lm"]
    assert df["R_PLAC"].tolist() == list(study.estimates[:, ff.PARAMETERS.index("R_PLAC")])
