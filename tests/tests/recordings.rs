//! Scanner recordings through `fetalfarm submit`: the client ships the files inside the job,
//! the coordinator estimates the heart rate and aligns the recordings exactly as the library
//! does, and the results are bit-identical.

use fetalfarm_shared::fit::patients::scanner_patient;
use fetalfarm_shared::fit::recordings::{Take, Unit, site_diameter_cm, synthesize};
use fetalfarm_shared::job::JobSpec;
use fetalfarm_shared::methods::seeds;
use fetalfarm_shared::model::tracings::tr;
use fetalfarm_shared::{Record, SimConfig, TRACING_NAMES, model};
use fetalfarm_tests::*;

#[test]
fn recordings_fitted_through_submit_match_the_library_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let run = model::simulate(
        &scanner_patient(7),
        &SimConfig {
            heart_rate: Some(150.0),
            cycles: 21,
            record: Record::AllCycles,
            ..SimConfig::default()
        },
    )
    .unwrap();
    let t: Vec<f64> = (0..run.samples).map(|k| run.time(k)).collect();
    let mut rng = seeds::rng(7, 99);
    let mut job = String::from(
        "guesses = 2\nseed = 5\nsigma = 0.02\nfree = [\"R_PLAC\", \"C_PLAC\", \"R_BR\", \"E_sysL\"]\n\
         [psi]\nblock = 40\nbudget = 121\n[lm]\nmax_iterations = 4\n",
    );
    for (k, &i) in [tr::Q_MCA, tr::Q_AOM, tr::Q_VDUC, tr::p_UV]
        .iter()
        .enumerate()
    {
        let unit = if i == tr::p_UV {
            Unit::MmHg
        } else {
            Unit::CmPerS {
                diameter_cm: site_diameter_cm(i),
                profile: 0.5,
            }
        };
        let take = Take {
            start: (17.0 + 0.23 * k as f64) * 0.4,
            rate_hz: 200.0,
            samples: 240,
            noise: 0.02,
        };
        // CRLF line ends, as from a spreadsheet.
        let text = synthesize(&t, run.series(i), unit, &take, &mut rng).replace('\n', "\r\n");
        std::fs::write(d.join(format!("r{k}.csv")), text).unwrap();
        job.push_str(&format!(
            "\n[[recording]]\ntracing = \"{}\"\nfile = \"r{k}.csv\"\nunit = \"{}\"\n",
            TRACING_NAMES[i],
            unit.label()
        ));
        if let Unit::CmPerS { diameter_cm, .. } = unit {
            job.push_str(&format!("diameter_cm = {diameter_cm}\n"));
        }
    }
    std::fs::write(d.join("job.toml"), job).unwrap();
    let spec = JobSpec::from_toml_file(&d.join("job.toml")).unwrap();
    let local = spec.resolve().unwrap();
    let bpm = local.heart_rate_estimate.as_ref().unwrap().bpm;
    assert!((bpm - 150.0).abs() < 1.0, "{bpm}");
    let want = reference(&spec);
    let (_db, coord) = Coordinator::fresh(&[]);
    let _w = worker(&coord.url(), 1, 2, "w");
    runtime().block_on(async {
        let mut c = connect(&coord.url()).await;
        let (_, got) = run_to_done(&mut c, &spec).await;
        assert_identical(&want, &got);
    });
}
