//! Per-job caps: an absurd job is refused before anything is computed, naming the field.

use fetalfarm_shared::job::{JobLimits, JobSpec};

fn ok() -> JobSpec {
    JobSpec {
        case: Some("B".into()),
        guesses: 1,
        ..JobSpec::default()
    }
}

#[test]
fn jobs_beyond_the_caps_are_refused_naming_the_field() {
    let mut block = ok();
    block.psi.block = 1_000_000_000;
    block.psi.budget = 2_000_000_000;
    let mut budget = ok();
    budget.psi.budget = 100_000_000;
    let mut candidates = ok();
    candidates.psi.candidates = 1000;
    let mut lm = ok();
    lm.lm.max_iterations = 1_000_000;
    let mut members = ok();
    members.method = "enkf".into();
    members.enkf.members = 50_000;
    let mut enkf_cycles = ok();
    enkf_cycles.method = "enkf+lm".into();
    enkf_cycles.enkf.cycles = 900;
    let mut runs = ok();
    runs.guesses = 1000;
    runs.psi.budget = 1_000_000;
    let cases: Vec<(JobSpec, &str)> = vec![
        (block, "psi.block"),
        (budget, "psi.budget"),
        (candidates, "psi.candidates"),
        (lm, "lm.max_iterations"),
        (members, "enkf.members"),
        (enkf_cycles, "enkf.cycles"),
        (runs, "guesses"),
        (
            JobSpec {
                guesses: 5000,
                ..ok()
            },
            "guesses",
        ),
        // 100000 cycles would run the synthetic patient for minutes: refused before it runs.
        (
            JobSpec {
                cycles: 100_000,
                ..ok()
            },
            "cycles",
        ),
        (JobSpec { dt: 1e-6, ..ok() }, "dt"),
    ];
    for (spec, field) in cases {
        let e = spec.resolve().unwrap_err();
        assert_eq!(e.field, field, "{e}");
        assert!(e.to_string().contains(field), "{e}");
    }
}

#[test]
fn the_caps_are_the_farms_and_a_job_within_them_passes() {
    let spec = ok();
    let job = spec.resolve().unwrap();
    JobLimits::default().check_job(&job).unwrap();
    // A farm with less memory refuses the same job's LM Jacobian, and only it.
    let small = JobLimits {
        max_memory_bytes: 1 << 20,
        ..JobLimits::default()
    };
    let e = spec.resolve_limited(&small, None, None).unwrap_err();
    assert_eq!(e.field, "lm.jacobian", "{e}");
    let e = small.check_job(&job).unwrap_err();
    assert_eq!(e.field, "lm.jacobian", "{e}");
    // PSI alone needs no Jacobian.
    let psi = JobSpec {
        method: "psi".into(),
        ..ok()
    };
    psi.resolve_limited(&small, None, None).unwrap();
    // Lower caps on the plain fields.
    let tight = JobLimits {
        max_cycles: 10,
        max_psi_block: 100,
        ..JobLimits::default()
    };
    assert_eq!(tight.check_spec(&spec).unwrap_err().field, "cycles");
    assert_eq!(tight.check_job(&job).unwrap_err().field, "cycles");
    let tight = JobLimits {
        max_psi_block: 100,
        ..JobLimits::default()
    };
    assert_eq!(tight.check_job(&job).unwrap_err().field, "psi.block");
}
