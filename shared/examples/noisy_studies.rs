//! The noisy-data studies of docs/RESULTS.md: growth-restricted synthetic patients
//! (`fit::patients::growth_restricted`), cases B and C, white noise of 0–5%, with and without
//! the default prior, PSI+LM and EnKF+LM; and the check of `fetalfarm design`'s ranking.
//!
//! ```sh
//! cargo run --release -p fetalfarm-shared --example noisy_studies -- GROUP... > rows.md
//! ```
//! Groups: `must` (case B, 2%, default prior, PSI+LM and EnKF+LM, 3 guesses, patients 1 and 2),
//! `noprior` (the same without a prior, PSI+LM, one guess), `levels` (noise 0, 1%, 5%, one guess),
//! `caseC` (case C at 2%), `design` (case C plus the design's top or bottom tracing),
//! `design_flows` (the same among the flows only), `seeds` (patients 3 and 1, three noise
//! seeds), `sweep` (patients 4–6, four noise seeds each, both routes), `enkf`
//! (EnKF+LM at 1% and 5% and case C). Each row: one guess of one configuration.

use std::sync::Arc;
use std::time::Instant;

use fetalfarm_shared::fit::evaluator::LocalEvaluator;
use fetalfarm_shared::fit::objective::{Objective, Targets};
use fetalfarm_shared::fit::patients::growth_restricted;
use fetalfarm_shared::fit::recordings::SigmaSpec;
use fetalfarm_shared::job::{Job, JobSpec};
use fetalfarm_shared::methods::posterior::{self, Verdict};
use fetalfarm_shared::methods::study::run_study;
use fetalfarm_shared::methods::{design, study::RunResult};
use fetalfarm_shared::model::params::KEY_PARAMS;
use fetalfarm_shared::{ObservationSet, PARAM_NAMES, ParameterSet, TRACING_NAMES};

fn truth_toml(ps: &ParameterSet) -> String {
    let mut s = String::from("[parameters]\n");
    for (k, v) in ps.to_map() {
        s.push_str(&format!("{k} = {v:?}\n"));
    }
    s
}

#[derive(Clone)]
struct Config {
    patient: u64,
    case: &'static str,
    noise: f64,
    prior: bool,
    method: &'static str,
    guesses: u32,
    seed: u64,
    /// Tracings added to the case (design check).
    extra: Vec<usize>,
}

fn job(c: &Config) -> Job {
    let truth = growth_restricted(c.patient);
    let spec = JobSpec {
        case: Some(c.case.into()),
        method: c.method.into(),
        guesses: c.guesses,
        seed: c.seed,
        noise: c.noise,
        sigma: Some(SigmaSpec::Level(if c.noise > 0.0 { c.noise } else { 0.01 })),
        prior: Some(fetalfarm_shared::fit::prior::PriorSpec::Named(
            if c.prior { "default" } else { "none" }.into(),
        )),
        ..JobSpec::default()
    };
    let mut job = spec
        .resolve_with(Some(&truth_toml(&truth)), None)
        .expect("a valid job");
    if !c.extra.is_empty() {
        let mut set = ObservationSet::from_case(c.case).expect("a case").indices();
        set.extend(&c.extra);
        let t = Targets::synthetic(&truth, &ObservationSet::Custom(set), &job.sim)
            .expect("runs")
            .with_noise(c.noise, c.seed)
            .expect("a level");
        let sigma = vec![spec.sigma.and_then(SigmaSpec::level).expect("set"); t.observed.len()];
        job.objective = Arc::new(Objective::bayesian(
            t,
            job.metric,
            Some(sigma),
            job.objective.prior.clone(),
        ));
    }
    job
}

fn row(c: &Config, job: &Job, r: &RunResult, post: Option<&posterior::Posterior>, secs: f64) {
    let truth = job.truth.expect("synthetic");
    let errs: Vec<f64> = KEY_PARAMS
        .iter()
        .map(|&i| 100.0 * ((r.estimate.get(i) - truth.get(i)) / truth.get(i)).abs())
        .collect();
    let mean = errs.iter().sum::<f64>() / errs.len() as f64;
    let (maxv, maxi) = errs
        .iter()
        .enumerate()
        .fold((0.0, 0), |a, (k, &v)| if v > a.0 { (v, k) } else { a });
    let (cov, key_cov, chi, not_id, key_sd) = match post {
        Some(p) => {
            let (h, n) = p.coverage(&truth);
            let key: Vec<&posterior::ParamPosterior> = p
                .params
                .iter()
                .filter(|q| KEY_PARAMS.iter().any(|&k| PARAM_NAMES[k] == q.name))
                .collect();
            let kh = key
                .iter()
                .filter(|q| {
                    let t = truth.get(fetalfarm_shared::model::params::index_of(&q.name).unwrap());
                    q.interval95[0] <= t && t <= q.interval95[1]
                })
                .count();
            let ksd = key.iter().map(|q| q.sd_log).sum::<f64>() / key.len() as f64;
            let not: Vec<&str> = p
                .params
                .iter()
                .filter(|q| q.verdict == Verdict::NotIdentified)
                .map(|q| q.name.as_str())
                .collect();
            (
                format!("{h}/{n}"),
                format!("{kh}/{}", key.len()),
                format!("{:.2}", p.data_chi2 / p.data_n as f64),
                format!("{}", not.len()),
                format!("{ksd:.3}"),
            )
        }
        None => ("–".into(), "–".into(), "–".into(), "–".into(), "–".into()),
    };
    let extra: Vec<&str> = c.extra.iter().map(|&i| TRACING_NAMES[i]).collect();
    println!(
        "| GR{} | {}{} | {}% | {} | {} | {} | {} | {:.1} | {:.1} ({}) | {} | {} | {} | {} | {} | {:.0} |",
        c.patient,
        c.case,
        if extra.is_empty() {
            String::new()
        } else {
            format!("+{}", extra.join("+"))
        },
        100.0 * c.noise,
        if c.prior { "default" } else { "none" },
        r.method.name(),
        c.seed,
        r.guess,
        mean,
        maxv,
        PARAM_NAMES[KEY_PARAMS[maxi]],
        cov,
        key_cov,
        key_sd,
        chi,
        not_id,
        secs
    );
}

fn run(c: &Config) {
    let job = job(c);
    let ev = LocalEvaluator::new(
        job.objective.clone(),
        job.sim,
        LocalEvaluator::default_threads(),
    );
    let t0 = Instant::now();
    let runs = run_study(&job, &ev, &|_| {});
    let secs = t0.elapsed().as_secs_f64() / c.guesses as f64;
    let posts = posterior::of_runs(&job, &runs, LocalEvaluator::default_threads());
    for (r, p) in runs.iter().zip(&posts) {
        row(c, &job, r, p.as_ref(), secs);
    }
    if c.case == "C"
        && c.extra.is_empty()
        && let Some(Some(p)) = posts.last()
    {
        let not: Vec<&str> = p
            .params
            .iter()
            .filter(|q| q.verdict == Verdict::NotIdentified)
            .map(|q| q.name.as_str())
            .collect();
        eprintln!(
            "case C, GR{}, {}: not identified: {}",
            c.patient,
            c.method,
            not.join(", ")
        );
    }
}

fn base(patient: u64) -> Config {
    Config {
        patient,
        case: "B",
        noise: 0.02,
        prior: true,
        method: "psi+lm",
        guesses: 1,
        seed: 1,
        extra: Vec::new(),
    }
}

fn main() {
    let groups: Vec<String> = std::env::args().skip(1).collect();
    println!(
        "| patient | case | noise | prior | method | seed | guess | key-12 mean \\|err\\| % | largest % | 72 intervals hold truth | key-12 hold | key mean sd (log) | χ²/n | not identified | s per guess |"
    );
    println!("|---|---|---:|---|---|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|");
    for g in &groups {
        match g.as_str() {
            "must" => {
                for patient in [1, 2] {
                    for method in ["psi+lm", "enkf+lm"] {
                        run(&Config {
                            method,
                            guesses: 3,
                            seed: patient,
                            ..base(patient)
                        });
                    }
                }
            }
            "quick" => run(&base(1)),
            "noprior" => {
                for patient in [1, 2] {
                    run(&Config {
                        prior: false,
                        seed: patient,
                        ..base(patient)
                    });
                }
            }
            "levels" => {
                for patient in [1, 2] {
                    for noise in [0.0, 0.01, 0.05] {
                        run(&Config {
                            noise,
                            seed: patient + 10,
                            ..base(patient)
                        });
                    }
                }
            }
            "seeds" => {
                for patient in [3, 1] {
                    for seed in [21, 22, 23] {
                        run(&Config {
                            seed,
                            ..base(patient)
                        });
                    }
                }
            }
            "sweep" => {
                for patient in [4, 5, 6] {
                    for seed in [31, 32, 33, 34] {
                        for method in ["psi+lm", "enkf+lm"] {
                            run(&Config {
                                seed,
                                method,
                                ..base(patient)
                            });
                        }
                    }
                }
            }
            "caseC" => {
                for patient in [1, 2] {
                    run(&Config {
                        case: "C",
                        seed: patient,
                        ..base(patient)
                    });
                }
            }
            "design" | "design_flows" => {
                let d = design::rank(
                    &ParameterSet::reference(),
                    &fetalfarm_shared::fit::observation::SET_C,
                    &|_| 0.02,
                    0.02,
                    Some(&fetalfarm_shared::fit::prior::Prior::around(
                        &ParameterSet::reference(),
                        0.5,
                        &(0..72).collect::<Vec<_>>(),
                    )),
                    &fetalfarm_shared::fit::bounds::Bounds::around(
                        &ParameterSet::reference(),
                        10.0,
                    ),
                    &fetalfarm_shared::SimConfig::default(),
                    fetalfarm_shared::methods::posterior::PosteriorJacobian::Exact,
                    LocalEvaluator::default_threads(),
                )
                .expect("design");
                eprintln!("{}", design::table(&d));
                let idx = |name: &str| {
                    fetalfarm_shared::model::tracings::tracing_index(name).expect("a tracing")
                };
                // `design`: the top and bottom of the whole ranking; `design_flows`: of the
                // flows only (Q_*, what a Doppler probe can add).
                let ranked: Vec<&str> = d
                    .candidates
                    .iter()
                    .map(|c| c.tracing.as_str())
                    .filter(|t| g == "design" || t.starts_with("Q_"))
                    .collect();
                let top = idx(ranked[0]);
                let bottom = idx(ranked[ranked.len() - 1]);
                for patient in [1, 2] {
                    for extra in [top, bottom] {
                        run(&Config {
                            case: "C",
                            seed: patient,
                            extra: vec![extra],
                            ..base(patient)
                        });
                    }
                }
            }
            "enkf" => {
                for patient in [1, 2] {
                    for (case, noise) in [("B", 0.01), ("B", 0.05), ("C", 0.02)] {
                        run(&Config {
                            case,
                            noise,
                            method: "enkf+lm",
                            seed: patient + 10,
                            ..base(patient)
                        });
                    }
                }
            }
            other => eprintln!("unknown group {other}"),
        }
    }
}
