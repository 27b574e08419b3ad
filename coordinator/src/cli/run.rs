use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use fetalfarm_shared::evaluator::LocalEvaluator;
use fetalfarm_shared::job::JobSpec;
use fetalfarm_shared::study::{Progress, run_study};
use fetalfarm_shared::study_report::{Study, guess_pi_spread, write_study};
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};

/// The job flags; each overrides the same field of `--job FILE.toml`.
#[derive(Debug, clap::Args, Clone, Default)]
pub struct JobArgs {
    /// Job file (TOML) with any of the fields below, and PSI/LM settings.
    #[arg(long, value_name = "FILE.toml")]
    pub job: Option<PathBuf>,
    /// Observation set: A (all 59 tracings), B (15) or C (6).
    #[arg(long)]
    pub case: Option<String>,
    /// Parameter file of the synthetic patient (default: the reference fetus).
    #[arg(long, value_name = "FILE.toml")]
    pub truth: Option<PathBuf>,
    /// Measured tracings (CSV in the `simulate` format) instead of a synthetic patient.
    #[arg(long, value_name = "FILE.csv")]
    pub targets: Option<PathBuf>,
    /// psi or psi+lm.
    #[arg(long)]
    pub method: Option<String>,
    /// l2 or fft.
    #[arg(long)]
    pub metric: Option<String>,
    /// Number of initial guesses.
    #[arg(long)]
    pub guesses: Option<u32>,
    /// Seed of every random draw.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Relative noise added to the targets.
    #[arg(long)]
    pub noise: Option<f64>,
    /// PSI forward runs per guess.
    #[arg(long, value_name = "RUNS")]
    pub psi_budget: Option<usize>,
    /// LM iterations (Jacobians) per guess.
    #[arg(long, value_name = "N")]
    pub lm_iterations: Option<usize>,
}

impl JobArgs {
    /// The job: the file's fields, overridden by the flags given.
    pub fn spec(&self) -> anyhow::Result<JobSpec> {
        let mut s = match &self.job {
            Some(p) => JobSpec::from_toml_file(p)?,
            None => JobSpec::default(),
        };
        if let Some(v) = &self.case {
            s.case = Some(v.clone());
        }
        if let Some(v) = &self.truth {
            s.truth = Some(v.clone());
        }
        if let Some(v) = &self.targets {
            s.targets = Some(v.clone());
        }
        if let Some(v) = &self.method {
            s.method = v.clone();
        }
        if let Some(v) = &self.metric {
            s.metric = v.clone();
        }
        if let Some(v) = self.guesses {
            s.guesses = v;
        }
        if let Some(v) = self.seed {
            s.seed = v;
        }
        if let Some(v) = self.noise {
            s.noise = v;
        }
        if let Some(v) = self.psi_budget {
            s.psi.budget = v;
        }
        if let Some(v) = self.lm_iterations {
            s.lm.max_iterations = v;
        }
        Ok(s)
    }
}

#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(flatten)]
    job: JobArgs,
    /// Local threads (default: all cores; results do not depend on it).
    #[arg(long)]
    threads: Option<usize>,
    /// Output directory (created if need be).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let mut spec = a.job.spec()?;
    if let Some(t) = a.threads {
        spec.threads = Some(t);
    }
    let job = spec.resolve()?;
    let threads = spec.threads.unwrap_or_else(LocalEvaluator::default_threads);
    std::fs::create_dir_all(&a.out)?;
    eprintln!(
        "{}: {} guesses, {} observed tracings, {} threads",
        job.name,
        job.starts.len(),
        job.objective.targets.observed.len(),
        threads
    );
    let evaluator = LocalEvaluator::new(job.objective.clone(), job.sim, threads);
    let t0 = Instant::now();
    let stages = job.method.stages().len();
    let total = (job.starts.len() * stages) as u64;
    let bars = MultiProgress::new();
    let overall = bars.add(ProgressBar::new(total));
    overall.set_style(
        ProgressStyle::with_template(
            "{prefix:>8} [{bar:30}] {pos}/{len} stages  {elapsed} (eta {eta})",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    overall.set_prefix("study");
    let stage = bars.add(ProgressBar::new(1000));
    stage.set_style(
        ProgressStyle::with_template("{prefix:>8} [{bar:30}] {msg}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    let stage = Arc::new(Mutex::new(stage));
    let on_progress = |p: Progress| {
        let stage = stage.lock().expect("no panics while held");
        match p {
            Progress::Psi {
                guess,
                evaluations,
                fraction,
                best,
            } => {
                stage.set_prefix(format!("g{guess} psi"));
                stage.set_position((fraction * 1000.0) as u64);
                stage.set_message(format!("{evaluations} runs, objective {best:.3e}"));
            }
            Progress::Lm {
                guess,
                iteration,
                max_iterations,
                best,
            } => {
                stage.set_prefix(format!("g{guess} lm"));
                stage.set_position((iteration * 1000 / max_iterations.max(1)) as u64);
                stage.set_message(format!(
                    "iteration {iteration}/{max_iterations}, objective {best:.3e}"
                ));
            }
            Progress::Finished(r) => {
                overall.inc(1);
                bars.suspend(|| {
                    eprintln!(
                        "guess {:>3} {:<7} objective {:.3e}  {:>6} runs  {:>6.1} s  ({})",
                        r.guess,
                        r.method.name(),
                        r.objective,
                        r.evaluations,
                        r.seconds,
                        r.termination
                    )
                });
            }
        }
    };
    let runs = run_study(&job, &evaluator, &on_progress);
    let wall = t0.elapsed().as_secs_f64();
    stage.lock().expect("no panics").finish_and_clear();
    overall.finish_and_clear();
    let pi = guess_pi_spread(&job, threads);
    let study = Study {
        job,
        runs,
        pi_spread: pi,
        wall_seconds: wall,
        threads,
    };
    write_study(&a.out, &study).map_err(anyhow::Error::msg)?;
    if let Some(truth) = study.job.truth {
        for m in fetalfarm_shared::study::method_stats(&study.runs, &truth) {
            eprintln!(
                "{:<16} key parameters: mean |x̄| {:.2}%, largest {:.2}% ({})",
                m.method.label(study.job.metric),
                m.key_mean_abs_xbar,
                m.key_max_abs_xbar,
                m.key_max_param
            );
        }
    }
    println!(
        "wrote {} (wall time {:.1} s)",
        a.out.join("report.md").display(),
        wall
    );
    Ok(())
}
