//! `fetalfarm design`: which tracing to add next.

use std::path::PathBuf;

use anyhow::Context;
use fetalfarm_shared::fit::evaluator::LocalEvaluator;
use fetalfarm_shared::fit::prior::{DEFAULT_SD_LOG, Prior};
use fetalfarm_shared::methods::design::{rank, table};
use fetalfarm_shared::methods::posterior::PosteriorJacobian;
use fetalfarm_shared::{NUM_PARAMS, ParameterSet};

use super::run::JobArgs;

#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(flatten)]
    job: JobArgs,
    /// Evaluate at the best estimate (lowest objective) of this results.json instead of the
    /// reference fetus.
    #[arg(long, value_name = "results.json")]
    at: Option<PathBuf>,
    /// Also write the table and its numbers to DIR/design.md and DIR/design.json.
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Local threads.
    #[arg(long)]
    threads: Option<usize>,
}

/// The estimate of least objective in a results.json.
fn best_estimate(path: &PathBuf) -> anyhow::Result<ParameterSet> {
    let text = std::fs::read_to_string(path).with_context(|| format!("--at {}", path.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("--at {}", path.display()))?;
    let runs = v["runs"]
        .as_array()
        .with_context(|| format!("--at {}: no `runs` array", path.display()))?;
    let best = runs
        .iter()
        .filter(|r| r["objective"].as_f64().is_some())
        .min_by(|a, b| {
            a["objective"]
                .as_f64()
                .unwrap_or(f64::INFINITY)
                .total_cmp(&b["objective"].as_f64().unwrap_or(f64::INFINITY))
        })
        .with_context(|| format!("--at {}: no run with an objective", path.display()))?;
    serde_json::from_value(best["estimate"].clone())
        .with_context(|| format!("--at {}: the best run's `estimate`", path.display()))
}

pub fn run(a: Args) -> anyhow::Result<()> {
    anyhow::ensure!(a.threads != Some(0), "--threads must be at least 1");
    let spec = a.job.spec()?;
    let job = spec.resolve()?;
    let obj = &job.objective;
    let observed = obj.targets.observed.clone();
    let sigma_of = |i: usize| {
        let j = observed.iter().position(|&o| o == i);
        match (&obj.sigma, j) {
            (Some(s), Some(j)) => s[j],
            _ => spec.sigma.and_then(|s| s.level()).unwrap_or(0.02),
        }
    };
    let sigma = spec
        .sigma
        .and_then(|s| s.level())
        .or(if spec.noise > 0.0 {
            Some(spec.noise)
        } else {
            None
        })
        .unwrap_or(0.02);
    let (prior, prior_note) = match &obj.prior {
        Some(p) => (p.clone(), "the job's prior"),
        None => (
            Prior::around(&ParameterSet::reference(), DEFAULT_SD_LOG, &job.bounds.free),
            "the default prior (the job has none; without one the unobserved directions are unbounded)",
        ),
    };
    let at = match &a.at {
        Some(p) => best_estimate(p)?,
        None => ParameterSet::reference(),
    };
    let threads = a.threads.unwrap_or_else(LocalEvaluator::default_threads);
    let d = rank(
        &at,
        &observed,
        &sigma_of,
        sigma,
        Some(&prior),
        &job.bounds,
        &job.sim,
        // J as the job's posterior takes it.
        PosteriorJacobian::of(job.lm.jacobian),
        threads,
    )?;
    let mut text = format!(
        "# Which tracing to add next\n\nAt {}, {} free parameters ({} of the 72), {}; {}.\n\n",
        match &a.at {
            Some(p) => format!("the best estimate of {}", p.display()),
            None => "the reference fetus".into(),
        },
        job.bounds.free.len(),
        if job.bounds.free.len() == NUM_PARAMS {
            "all"
        } else {
            "some"
        },
        prior_note,
        match d.jacobian {
            Some(PosteriorJacobian::Exact) => "one exact Jacobian".to_string(),
            _ => format!("{} forward runs", d.evaluations),
        }
    );
    text.push_str(&table(&d));
    print!("{text}");
    if let Some(dir) = &a.out {
        std::fs::create_dir_all(dir)?;
        std::fs::write(dir.join("design.md"), &text)?;
        std::fs::write(dir.join("design.json"), serde_json::to_string_pretty(&d)?)?;
    }
    Ok(())
}
