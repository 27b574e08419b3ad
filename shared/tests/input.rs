//! What a job's input may be: a spec resolved from what came with it names no file it
//! opens, local files are read with a cap, and the messages of bad input name the field at
//! fault (the block, not the budget; a duplicate in `free`; a CSV's byte-order mark is not
//! part of its header).

use std::path::PathBuf;

use fetalfarm_shared::fit::recordings::RecordingSpec;
use fetalfarm_shared::job::{JobLimits, JobSpec};
use fetalfarm_shared::limits;

fn small() -> JobSpec {
    JobSpec {
        case: Some("B".into()),
        guesses: 1,
        method: "psi".into(),
        free: Some(vec!["R_PLAC".into()]),
        ..JobSpec::default()
    }
}

fn recording(file: &str, content: Option<&str>) -> RecordingSpec {
    toml::from_str::<RecordingSpec>(&format!(
        "tracing = \"Q_PLAC\"\nunit = \"ml/s\"\nfile = {file:?}\n"
    ))
    .map(|mut r| {
        r.content = content.map(str::to_string);
        r
    })
    .unwrap()
}

#[test]
fn a_shipped_spec_naming_a_file_without_its_content_is_refused_and_nothing_is_read() {
    let dir = tempfile::tempdir().unwrap();
    // Real, readable files: refused all the same, since they were not shipped.
    let patient = dir.path().join("patient.toml");
    std::fs::write(&patient, "[parameters]\nR_PLAC = 5.78\n").unwrap();
    let limits = JobLimits::default();
    let with_truth = JobSpec {
        truth: Some(patient.clone()),
        ..small()
    };
    // Locally the file is read …
    with_truth.resolve().unwrap();
    // … shipped, it must come with its content.
    let e = with_truth.resolve_shipped(&limits, None, None).unwrap_err();
    assert_eq!(e.field, "truth", "{e}");
    assert!(e.message.contains("did not come with the job"), "{e}");
    let job = with_truth
        .resolve_shipped(&limits, Some("[parameters]\nR_PLAC = 5.78\n"), None)
        .unwrap();
    assert_eq!(
        job.truth.unwrap().get(30),
        with_truth.resolve().unwrap().truth.unwrap().get(30)
    );

    let with_targets = JobSpec {
        targets: Some(dir.path().join("targets.csv")),
        ..small()
    };
    let e = with_targets
        .resolve_shipped(&limits, None, None)
        .unwrap_err();
    assert_eq!(e.field, "targets", "{e}");

    let mut with_recordings = small();
    with_recordings.case = None;
    with_recordings.recordings = vec![
        recording("a.csv", Some("t,value\n0,1\n")),
        recording("/etc/hostname", None),
    ];
    let e = with_recordings
        .resolve_shipped(&limits, None, None)
        .unwrap_err();
    assert_eq!(e.field, "recording[1].file", "{e}");
    assert!(e.message.contains("/etc/hostname"), "{e}");
}

#[test]
fn local_files_are_read_with_a_cap_and_an_empty_one_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let empty = dir.path().join("empty.csv");
    std::fs::write(&empty, "").unwrap();
    let e = JobSpec {
        targets: Some(empty.clone()),
        ..small()
    }
    .resolve()
    .unwrap_err();
    assert_eq!(e.field, "targets", "{e}");
    assert!(e.message.contains("empty.csv is empty"), "{e}");
    // An endless truth stops at its cap.
    let e = JobSpec {
        truth: Some(PathBuf::from("/dev/zero")),
        ..small()
    }
    .resolve()
    .unwrap_err();
    assert_eq!(e.field, "truth", "{e}");
    assert!(
        e.message
            .contains(&format!("cap of {} bytes", limits::MAX_TRUTH_BYTES)),
        "{e}"
    );
}

#[test]
fn bad_fields_are_named_for_what_they_are() {
    // A block beyond the cap is the block's fault, whatever the budget.
    let mut block = small();
    block.psi.block = 1_000_000_000;
    let e = block.resolve().unwrap_err();
    assert_eq!(e.field, "psi.block", "{e}");
    // A budget too small for the block is the budget's.
    let mut budget = small();
    budget.psi.budget = 100;
    let e = budget.resolve().unwrap_err();
    assert_eq!(e.field, "psi.budget", "{e}");
    // A parameter named twice in `free`.
    let dup = JobSpec {
        free: Some(vec!["R_PLAC".into(), "C_PLAC".into(), "R_PLAC".into()]),
        ..small()
    };
    let e = dup.resolve().unwrap_err();
    assert_eq!(e.field, "free", "{e}");
    assert!(e.message.contains("`R_PLAC` is named twice"), "{e}");
    // A tracing that the job does not observe is called that, not unknown.
    let mut sigma = small();
    sigma.sigma = Some(fetalfarm_shared::fit::recordings::SigmaSpec::Level(0.02));
    sigma.sigma_tracing.insert("V_LA".into(), 0.05);
    let e = sigma.resolve().unwrap_err();
    assert_eq!(e.field, "sigma_tracing.V_LA", "{e}");
    assert!(
        e.message.contains("V_LA is not observed in this job"),
        "{e}"
    );
    // Absurd thread counts.
    let e = JobSpec {
        threads: Some(1_000_000),
        ..small()
    }
    .resolve()
    .unwrap_err();
    assert_eq!(e.field, "threads", "{e}");
}

#[test]
fn a_csv_with_a_byte_order_mark_reads_as_without() {
    // Case B's first tracing, sampled on the model's grid.
    let job = small().resolve().unwrap();
    let targets = &job.objective.targets;
    let name = fetalfarm_shared::TRACING_NAMES[targets.observed[0]];
    let mut csv = format!("t,{name}\n");
    for (k, v) in targets.values[0].iter().enumerate() {
        csv.push_str(&format!("{},{v}\n", k as f64 * job.sim.dt));
    }
    let spec = JobSpec {
        case: None,
        targets: Some("measured.csv".into()),
        ..small()
    };
    let plain = spec.resolve_with(None, Some(&csv)).unwrap();
    let bom = spec
        .resolve_with(None, Some(&format!("\u{feff}{csv}")))
        .unwrap();
    assert_eq!(plain.objective.targets.observed, vec![targets.observed[0]]);
    assert_eq!(plain.objective.targets.values, bom.objective.targets.values);
}
