//! The files of a finished study: `report.md` (tables like the paper's, figures linked),
//! `results.json`, CSVs and SVG figures.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use serde::Serialize;

use crate::fit::evaluator::map_runs;
use crate::fit::guesses::{PiSpread, pi_spread};
use crate::fit::observation::SET_B;
use crate::job::{Job, Method};
use crate::methods::posterior::{Posterior, PosteriorJacobian};
use crate::methods::study::{MethodStats, RunResult, method_stats, min_variance_pick};
use crate::model::params::KEY_PARAMS;
use crate::report::figures;
use crate::report::simulation::write_atomic;
use crate::{
    NUM_PARAMS, NUM_TRACINGS, PARAM_NAMES, ParameterSet, Simulator, TRACING_NAMES,
    pulsatility_index,
};

/// A finished study.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub struct Study {
    pub job: Job,
    pub runs: Vec<RunResult>,
    /// Table 1: how far the guesses' PIs are from the target's.
    pub pi_spread: Vec<PiSpread>,
    pub wall_seconds: f64,
    pub threads: usize,
    /// The Laplace posterior at each run's estimate (as `runs`).
    #[serde(default)]
    pub posteriors: Vec<Option<Posterior>>,
}

/// The PI sites of Table 1: the observed ones among the 15 Doppler sites of set B (all 15
/// for case A).
pub fn pi_sites(job: &Job) -> Vec<usize> {
    let obs = &job.objective.targets.observed;
    SET_B.iter().copied().filter(|i| obs.contains(i)).collect()
}

/// Table 1 of a job with a known truth (runs the truth and every guess).
pub fn guess_pi_spread(job: &Job, threads: usize) -> Vec<PiSpread> {
    let Some(truth) = job.truth else {
        return Vec::new();
    };
    let sim = Simulator::new(job.sim).expect("validated");
    let mut sets = vec![truth];
    sets.extend(job.starts.iter().copied());
    let runs = map_runs(&sim, &sets, threads, &|t| t.clone());
    let Ok(target) = &runs[0] else {
        return Vec::new();
    };
    let guesses: Vec<_> = runs[1..]
        .iter()
        .filter_map(|r| r.as_ref().ok().cloned())
        .collect();
    pi_spread(target, &guesses, &pi_sites(job))
}

#[derive(Serialize)]
struct RunJson<'a> {
    method: &'static str,
    guess: u32,
    start: &'a ParameterSet,
    estimate: &'a ParameterSet,
    objective: f64,
    evaluations: u64,
    seconds: f64,
    iterations: u64,
    termination: &'a str,
    trace: &'a [f64],
    /// Laplace posterior: 95% interval (parameter units) and sd of log θ per free parameter.
    #[serde(skip_serializing_if = "Option::is_none")]
    interval95: Option<BTreeMap<&'a str, [f64; 2]>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    sd_log: Option<BTreeMap<&'a str, f64>>,
    /// The EnKF ensemble's own final sd of log θ.
    #[serde(skip_serializing_if = "Option::is_none")]
    ensemble_sd_log: Option<BTreeMap<&'a str, f64>>,
    /// Per free parameter: posterior/prior sd ratio and verdict; the weakest directions.
    #[serde(skip_serializing_if = "Option::is_none")]
    identifiability: Option<serde_json::Value>,
    /// How many free parameters' intervals hold the truth (synthetic patients).
    #[serde(skip_serializing_if = "Option::is_none")]
    coverage: Option<[usize; 2]>,
}

/// Per method: the fraction of (guess, free parameter) pairs whose 95% interval holds the
/// truth, the hits and the total.
pub fn coverage_by_method(study: &Study) -> Vec<(Method, f64, usize, usize)> {
    let Some(truth) = study.job.truth else {
        return Vec::new();
    };
    let mut by: BTreeMap<Method, (usize, usize)> = BTreeMap::new();
    for (r, p) in study.runs.iter().zip(&study.posteriors) {
        if let Some(p) = p {
            let (h, n) = p.coverage(&truth);
            let e = by.entry(r.method).or_default();
            e.0 += h;
            e.1 += n;
        }
    }
    by.into_iter()
        .map(|(m, (h, n))| (m, h as f64 / n.max(1) as f64, h, n))
        .collect()
}

/// Where the job's heart rate came from.
fn heart_rate_source(job: &Job) -> &'static str {
    match (&job.heart_rate_estimate, job.sim.heart_rate) {
        (Some(_), _) => "estimated from the recordings",
        (None, Some(_)) => "job",
        (None, None) => "reference (0.43 s cycle)",
    }
}

/// The best final run (lowest objective of the last stage).
fn best_final(study: &Study) -> Option<&RunResult> {
    let final_method = *study
        .job
        .method
        .stages()
        .last()
        .expect("one stage at least");
    study
        .runs
        .iter()
        .filter(|r| r.method == final_method)
        .min_by(|a, b| a.objective.total_cmp(&b.objective))
}

/// How every target fits the best final estimate's run (shifts of the recordings, χ², RMS).
pub fn best_fits(study: &Study) -> Option<Vec<crate::fit::objective::TermFit>> {
    let best = best_final(study)?;
    let sim = Simulator::new(study.job.sim).ok()?;
    let run = sim.run(&best.estimate).ok()?;
    Some(study.job.objective.fits(&run))
}

/// The numerical error of the model's answer at the best final estimate, on the observed
/// tracings (report.md's "Numerical error at the estimate", results.json `numerics`).
pub fn best_numerics(study: &Study) -> Option<crate::report::numerics::Numerics> {
    let best = best_final(study)?;
    let job = &study.job;
    let mut observed = job.objective.tracings();
    observed.sort_unstable();
    observed.dedup();
    let sigma = |i: usize| -> Option<f64> {
        let targets = &job.objective.targets;
        if let (Some(s), Some(j)) = (
            &job.objective.sigma,
            targets.observed.iter().position(|&o| o == i),
        ) {
            return s.get(j).copied();
        }
        job.recordings
            .iter()
            .find(|r| r.tracing == TRACING_NAMES[i])
            .and_then(|r| r.sigma_averaged)
    };
    crate::report::numerics::at_estimate(&job.sim, &best.estimate, &observed, &sigma)
}

/// Each recording: what was read, averaged and fitted.
fn recordings_json(study: &Study) -> Vec<serde_json::Value> {
    let job = &study.job;
    let fits = best_fits(study).unwrap_or_default();
    let dt = job.sim.dt;
    job.recordings
        .iter()
        .map(|r| {
            let f = fits
                .iter()
                .find(|f| f.tracing == r.tracing && f.kind == "recording");
            let (gain, misfit) = recording_posterior(study, &r.tracing);
            serde_json::json!({
                "summary": r,
                "shift_samples": f.and_then(|f| f.shift),
                "shift_s": f.and_then(|f| f.shift).map(|s| s * dt),
                "fit_rms": f.map(|f| f.rms),
                "fit_chi2_per_n": f.map(|f| f.chi2 / f.n.max(1) as f64),
                "gain": gain.map(|g| serde_json::json!({
                    "scale": g.scale,
                    "interval95": g.interval95,
                    "sd_log": g.sd_log,
                    "prior_scale": g.prior_scale,
                    "prior_sd_log": g.prior_sd_log,
                    "implied_diameter_cm": r.diameter_cm.map(|d| implied_diameter(d, g.scale)),
                    "implied_diameter_interval95_cm": r.diameter_cm.map(|d| [
                        implied_diameter(d, g.interval95[1]),
                        implied_diameter(d, g.interval95[0]),
                    ]),
                })),
                "misfit": misfit,
            })
        })
        .collect()
}

/// The fitted gain and the χ² test of recording `tracing` at the best final estimate.
fn recording_posterior<'a>(
    study: &'a Study,
    tracing: &str,
) -> (
    Option<&'a crate::methods::posterior::GainPosterior>,
    Option<&'a crate::methods::misfit::TermMisfit>,
) {
    let Some(p) = crate::report::warnings::best_posterior(study) else {
        return (None, None);
    };
    (
        p.gains.iter().find(|g| g.tracing == tracing),
        p.misfit.as_ref().and_then(|m| {
            m.terms
                .iter()
                .find(|t| t.tracing == tracing && t.kind == "recording")
        }),
    )
}

/// The diameter a fitted scale implies, all of the level's error put on the caliper: the
/// stated flow ∝ d², so d·/√scale.
fn implied_diameter(stated_cm: f64, scale: f64) -> f64 {
    stated_cm / scale.sqrt()
}

/// The report's section on recordings and index targets.
fn recordings_section(study: &Study) -> String {
    let job = &study.job;
    let fits = best_fits(study).unwrap_or_default();
    let mut md = String::new();
    if !job.recordings.is_empty() {
        writeln!(md, "## Recordings\n").unwrap();
        writeln!(md, "Each recording cut into beats at the heart period from its first sample, averaged onto the model's cycle; its start is found at every evaluation as the continuous circular shift of the trial cycle that fits it best. Shift and fit at the best final estimate; spread = beat-to-beat sd about the mean beat, % of its peak; σ = the samples' noise level given, σ̄ = that of the mean beat the objective uses.\n").unwrap();
        md.push_str("| tracing | file | unit | samples | Hz | own period s | beats | spread % | σ % | σ̄ % | shift ms | fit RMS % | χ²/n |\n|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n");
        for r in &job.recordings {
            let f = fits
                .iter()
                .find(|f| f.tracing == r.tracing && f.kind == "recording");
            let pct = |v: Option<f64>| v.map_or("–".to_string(), |v| format!("{:.2}", 100.0 * v));
            writeln!(
                md,
                "| {} | {} | {} | {} | {:.0} | {} | {} | {:.2} | {} | {} | {} | {} | {} |",
                r.tracing,
                r.file,
                r.unit,
                r.samples,
                r.sampling_hz,
                r.own_period_s.map_or("–".into(), |p| format!("{p:.4}")),
                r.beats,
                100.0 * r.spread,
                pct(r.sigma),
                pct(r.sigma_averaged),
                f.and_then(|f| f.shift)
                    .map_or("–".into(), |s| format!("{:.2}", 1e3 * s * job.sim.dt)),
                pct(f.map(|f| f.rms)),
                f.map_or("–".into(), |f| format!(
                    "{:.2}",
                    f.chi2 / f.n.max(1) as f64
                )),
            )
            .unwrap();
        }
        md.push('\n');
        md.push_str(&noise_and_gain_table(study));
    }
    let indices: Vec<_> = fits
        .iter()
        .filter(|f| f.shift.is_none() && f.kind != "recording" && f.kind != "tracing")
        .collect();
    if !indices.is_empty() {
        writeln!(md, "## Index targets\n").unwrap();
        md.push_str(
            "| tracing | index | fitted | \\|fitted − target\\|/sd |\n|---|---|---:|---:|\n",
        );
        for f in indices {
            writeln!(
                md,
                "| {} | {} | {:.4} | {:.2} |",
                f.tracing,
                f.kind,
                f.rms,
                f.chi2.sqrt()
            )
            .unwrap();
        }
        md.push('\n');
    }
    md
}

/// Each recording's noise (given, or measured from its beats), its gain and its χ² test.
fn noise_and_gain_table(study: &Study) -> String {
    let job = &study.job;
    let mut md = String::from(
        "Noise: σ given, or measured from the beat-to-beat spread (`auto`, with the lag-one correlation ρ of its samples and the correlation time; the likelihood counts n·(1−ρ)/(1+ρ) effective samples). Scale = stated flow / model flow at the best estimate (1: the stated diameter, profile and angle are right), with its 95% interval; the diameter it implies puts all of the error on the caliper. χ² test against the noise (p < 0.01: does not fit).\n\n| tracing | σ % | source | ρ | corr. time ms | scale | 95% interval | prior scale (sd log) | stated d cm | implied d cm | χ² / expected | p |\n|---|---:|---|---:|---:|---:|---|---|---:|---:|---:|---:|\n",
    );
    for r in &job.recordings {
        let (g, m) = recording_posterior(study, &r.tracing);
        let (source, rho, tc) = match &r.noise {
            Some(e) => (
                "auto",
                format!("{:.2}", e.rho),
                format!("{:.1}", 1e3 * e.correlation_time_s),
            ),
            None => ("given", "–".into(), "–".into()),
        };
        writeln!(
            md,
            "| {} | {} | {source} | {rho} | {tc} | {} | {} | {} | {} | {} | {} | {} |",
            r.tracing,
            r.sigma.map_or("–".into(), |v| format!("{:.2}", 100.0 * v)),
            g.map_or("fixed".into(), |g| format!("{:.3}", g.scale)),
            g.map_or("–".into(), |g| format!(
                "[{:.3}, {:.3}]",
                g.interval95[0], g.interval95[1]
            )),
            g.map_or("–".into(), |g| format!(
                "{:.3} ({:.3})",
                g.prior_scale, g.prior_sd_log
            )),
            r.diameter_cm.map_or("–".into(), |d| format!("{d:.3}")),
            match (g, r.diameter_cm) {
                (Some(g), Some(d)) => format!("{:.3}", implied_diameter(d, g.scale)),
                _ => "–".into(),
            },
            m.map_or("–".into(), |m| format!(
                "{:.1} / {:.1}",
                m.chi2, m.expected
            )),
            m.map_or("–".into(), |m| {
                let p = format!("{:.2e}", m.p_value);
                if m.fails() { format!("**{p}**") } else { p }
            }),
        )
        .unwrap();
    }
    md.push('\n');
    md
}

/// One run of `results.json`, with its posterior's intervals when it has one.
fn run_json<'a>(job: &Job, r: &'a RunResult, post: Option<&'a Posterior>) -> RunJson<'a> {
    RunJson {
        method: r.method.name(),
        guess: r.guess,
        start: &r.start,
        estimate: &r.estimate,
        objective: r.objective,
        evaluations: r.evaluations,
        seconds: r.seconds,
        iterations: r.iterations,
        termination: &r.termination,
        trace: &r.trace,
        interval95: post.map(|p| {
            p.params
                .iter()
                .map(|q| (q.name.as_str(), q.interval95))
                .collect()
        }),
        sd_log: post.map(|p| {
            p.params
                .iter()
                .map(|q| (q.name.as_str(), q.sd_log))
                .collect()
        }),
        ensemble_sd_log: post.and_then(|p| {
            p.params
                .iter()
                .map(|q| q.ensemble_sd_log.map(|v| (q.name.as_str(), v)))
                .collect()
        }),
        identifiability: post.map(identifiability_json),
        coverage: match (post, job.truth) {
            (Some(p), Some(t)) => {
                let (h, n) = p.coverage(&t);
                Some([h, n])
            }
            _ => None,
        },
    }
}

/// A posterior's identifiability in `results.json`: the verdict per parameter, the weakest
/// directions, the data χ².
fn identifiability_json(p: &Posterior) -> serde_json::Value {
    serde_json::json!({
        "params": p.params.iter().map(|q| (q.name.clone(), serde_json::json!({
            "ratio": q.ratio,
            "prior_sd_log": q.prior_sd_log,
            "verdict": q.verdict,
        }))).collect::<serde_json::Map<_, _>>(),
        "weakest": p.weakest.iter().map(|d| serde_json::json!({
            "sd_log": d.sd_log,
            "components": d.components,
            "describe": d.describe(),
        })).collect::<Vec<_>>(),
        "weakest_key": p.weakest_key.iter().map(|d| serde_json::json!({
            "sd_log": d.sd_log,
            "components": d.components,
            "describe": d.describe(),
        })).collect::<Vec<_>>(),
        "data_chi2": p.data_chi2,
        "data_n": p.data_n,
        "residual_variance": p.residual_variance,
        "jacobian": p.jacobian,
    })
}

/// `results.json`.
pub fn results_json(study: &Study) -> String {
    let job = &study.job;
    let stats = job.truth.map(|t| method_stats(&study.runs, &t));
    let runs: Vec<RunJson> = study
        .runs
        .iter()
        .enumerate()
        .map(|(k, r)| run_json(job, r, study.posteriors.get(k).and_then(Option::as_ref)))
        .collect();
    let coverage: Vec<serde_json::Value> = coverage_by_method(study)
        .into_iter()
        .map(|(m, f, h, n)| serde_json::json!({"method": m.name(), "fraction": f, "hits": h, "total": n}))
        .collect();
    let timing = job
        .sim
        .timing()
        .expect("settings are validated with the job");
    let v = serde_json::json!({
        "heart_rate_bpm": timing.bpm(),
        "job": {
            "name": job.name,
            "case": job.observed_label,
            "method": job.method.name(),
            "metric": job.metric,
            "guesses": job.starts.len(),
            "seed": job.seed,
            "observed": job.objective.targets.names(),
            "solver": job.sim.solver.name(),
            "integrator": job.sim.integrator.name(),
            "periodic": job.sim.solver.periodic(),
            "cycles": job.sim.cycles,
            "dt": job.sim.dt,
            "heart_rate": {
                "bpm": timing.bpm(),
                "period_s": timing.t_c,
                "steps_per_cycle": job.sim.steps_per_cycle().expect("validated"),
                "asked_bpm": job.sim.heart_rate,
                "source": heart_rate_source(job),
                "estimated": job.heart_rate_estimate,
                "t_s": timing.t_s,
                "t_sa": timing.t_sa,
                "tau": timing.tau,
            },
            "psi": job.psi,
            "lm": job.lm,
            "sigma": job.objective.sigma,
            "prior": job.objective.prior.as_ref().map(|p| serde_json::json!({
                "median": p.median(),
                "sd_log": p.sd,
            })),
        },
        "truth": job.truth,
        "warnings": crate::report::warnings::warnings(study),
        "misfit": crate::report::warnings::best_posterior(study).and_then(|p| p.misfit.as_ref()),
        "numerics": best_numerics(study),
        "recordings": recordings_json(study),
        "targets_fit": best_fits(study),
        "wall_seconds": study.wall_seconds,
        "threads": study.threads,
        "pi_spread": study.pi_spread,
        "runs": runs,
        "stats": stats,
        "coverage95": coverage,
    });
    serde_json::to_string_pretty(&v).expect("plain data serialises")
}

fn fmt(v: f64) -> String {
    if v.is_finite() {
        format!("{v:.1}")
    } else {
        "–".into()
    }
}

/// The paper's Tables 3–4 layout for the key parameters plus the Average row.
pub fn key_table(stats: &[MethodStats], metric: crate::fit::objective::Metric) -> String {
    let mut s = String::from("| Parameter |");
    for m in stats {
        write!(s, " {} x̄ | σ |", m.method.label(metric)).unwrap();
    }
    s.push_str("\n|---|");
    for _ in stats {
        s.push_str("---:|---:|");
    }
    s.push('\n');
    for &i in &KEY_PARAMS {
        write!(s, "| {} |", PARAM_NAMES[i]).unwrap();
        for m in stats {
            write!(
                s,
                " {} | {} |",
                fmt(m.params[i].xbar),
                fmt(m.params[i].sigma)
            )
            .unwrap();
        }
        s.push('\n');
    }
    s.push_str("| **Average** |");
    for m in stats {
        write!(
            s,
            " **{}** | **{}** |",
            fmt(m.key_mean_abs_xbar),
            fmt(m.key_mean_sigma)
        )
        .unwrap();
    }
    s.push('\n');
    s
}

/// `params.csv`: all 72 parameters, truth and per method mean estimate, x̄, σ.
pub fn params_csv(stats: &[MethodStats]) -> String {
    let mut s = String::from("parameter,truth");
    for m in stats {
        let n = m.method.name();
        write!(s, ",{n}_mean,{n}_xbar,{n}_sigma").unwrap();
    }
    s.push('\n');
    for i in 0..NUM_PARAMS {
        write!(s, "{},{}", PARAM_NAMES[i], stats[0].params[i].truth).unwrap();
        for m in stats {
            let p = &m.params[i];
            write!(s, ",{},{},{}", p.mean, p.xbar, p.sigma).unwrap();
        }
        s.push('\n');
    }
    s
}

/// `runs.csv`: one row per (method, guess) with its 72 estimates.
pub fn runs_csv(runs: &[RunResult]) -> String {
    let mut s = String::from("method,guess,objective,evaluations,seconds");
    for n in PARAM_NAMES {
        write!(s, ",{n}").unwrap();
    }
    s.push('\n');
    for r in runs {
        write!(
            s,
            "{},{},{},{},{:.3}",
            r.method.name(),
            r.guess,
            r.objective,
            r.evaluations,
            r.seconds
        )
        .unwrap();
        for i in 0..NUM_PARAMS {
            write!(s, ",{}", r.estimate.get(i)).unwrap();
        }
        s.push('\n');
    }
    s
}

/// % change of the PI of each of the 15 Doppler sites for +1% of each parameter, one at a
/// time, around `at`. Rows: parameters; columns: [`SET_B`].
pub fn pi_sensitivity(at: &ParameterSet, sim: &Simulator, threads: usize) -> Option<Vec<Vec<f64>>> {
    let mut sets = vec![*at];
    for i in 0..NUM_PARAMS {
        let mut p = *at;
        p.set(i, at.get(i) * 1.01).ok()?;
        sets.push(p);
    }
    let pis = map_runs(sim, &sets, threads, &|t| {
        SET_B.map(|i| pulsatility_index(t.last_cycle(i)))
    });
    let base = pis[0].as_ref().ok()?;
    Some(
        pis[1..]
            .iter()
            .map(|r| match r {
                Ok(p) => (0..SET_B.len())
                    .map(|c| 100.0 * (p[c] - base[c]) / base[c])
                    .collect(),
                Err(_) => vec![f64::NAN; SET_B.len()],
            })
            .collect(),
    )
}

/// Writes files of a report into its directory.
struct Files<'a>(&'a Path);

impl Files<'_> {
    fn write(&self, name: &str, body: &str) -> Result<(), String> {
        let p = self.0.join(name);
        write_atomic(&p, body.as_bytes()).map_err(|e| format!("cannot write {}: {e}", p.display()))
    }
}

/// Writes the report files into `dir`.
pub fn write_study(dir: &Path, study: &Study) -> Result<(), String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("cannot create {}: {e}", dir.display()))?;
    let files = Files(dir);
    let job = &study.job;
    let sim = Simulator::new(job.sim).map_err(|e| e.to_string())?;
    files.write("results.json", &results_json(study))?;
    files.write("runs.csv", &runs_csv(&study.runs))?;

    let final_method = *job.method.stages().last().expect("one stage at least");
    let best = study
        .runs
        .iter()
        .filter(|r| r.method == final_method)
        .min_by(|a, b| a.objective.total_cmp(&b.objective));

    let mut md = header_section(study, &sim, final_method)?;
    md.push_str(&recordings_section(study));
    md.push_str(&pi_spread_section(study));
    md.push_str(&runs_section(study));
    match job.truth {
        Some(truth) => md.push_str(&truth_section(&files, study, &truth)?),
        None => md.push_str("## Figures\n\n- [fit.svg](fit.svg): fitted against target tracings (Fig. 3)\n- [sensitivity.svg](sensitivity.svg): PI sensitivity at the best estimate (Fig. 7)\n\n![fit](fit.svg)\n"),
    }
    if let Some(best) = best {
        md.push_str(&intervals_section(&files, study, best, final_method)?);
        fit_figures(&files, study, &sim, best, final_method)?;
    }
    md.push_str(&enkf_section(&files, study)?);
    match best_numerics(study) {
        Some(n) => md.push_str(&n.section()),
        None if best.is_some() => md.push_str(
            "## Numerical error at the estimate\n\nNot measured: a refined run at the best \
             estimate failed.\n\n",
        ),
        None => {}
    }
    files.write("report.md", &md)
}

/// report.md's title, the job in one paragraph, heart rate, wall time and settings.
fn header_section(study: &Study, sim: &Simulator, final_method: Method) -> Result<String, String> {
    let job = &study.job;
    let mut md = String::new();
    writeln!(md, "# fetalfarm study: {}\n", job.name).unwrap();
    md.push_str(&crate::report::warnings::section(study));
    writeln!(
        md,
        "Case {} ({} observed tracings: {}), method {}, metric {}, {} guesses, seed {}.",
        job.observed_label,
        job.objective.targets.observed.len(),
        job.objective.targets.names().join(", "),
        job.method.name(),
        job.metric.label(),
        job.starts.len(),
        job.seed
    )
    .unwrap();
    let timing = sim.config().timing().map_err(|e| e.to_string())?;
    writeln!(
        md,
        "Heart rate {:.2} bpm ({}): the model's cycle is {} steps of {} s = {:.4} s, systole {:.4} s, atrial systole {:.4} s from {:.4} s before the ventricular one.",
        timing.bpm(),
        match (&job.heart_rate_estimate, job.sim.heart_rate) {
            (Some(e), _) => format!(
                "estimated from the recordings: {:.2} ± {:.2} bpm, period rounded to whole steps",
                e.bpm, e.standard_error_bpm
            ),
            (None, Some(hr)) => format!("job: {hr} bpm, period rounded to whole steps"),
            (None, None) => "the paper's 0.43 s cycle".to_string(),
        },
        sim.activation().steps_per_cycle(),
        job.sim.dt,
        timing.t_c,
        timing.t_s,
        timing.t_sa,
        timing.tau
    )
    .unwrap();
    writeln!(
        md,
        "Solver `{}`: {}.",
        job.sim.solver.name(),
        match job.sim.solver.periodic() {
            Some(p) => format!(
                "the periodic orbit ({} at that step, to {:e} of each state's range, at most {} cycles)",
                job.sim.integrator.name(),
                p.tolerance,
                p.max_cycles
            ),
            None => format!(
                "the paper's run ({} at that step, {} cycles from the fixed initial state, the last recorded)",
                job.sim.integrator.name(),
                job.sim.cycles
            ),
        }
    )
    .unwrap();
    let evals: u64 = final_runs(&study.runs, final_method)
        .map(|r| r.evaluations)
        .sum();
    writeln!(
        md,
        "Wall time {:.1} s on {} thread{}; {} forward runs ({:.0} per second).\n",
        study.wall_seconds,
        study.threads,
        if study.threads == 1 { "" } else { "s" },
        evals,
        evals as f64 / study.wall_seconds
    )
    .unwrap();
    // The settings of the stages this job's method runs.
    let mut stages = Vec::new();
    if matches!(job.method, Method::Psi | Method::PsiLm) {
        stages.push(format!(
            "PSI: blocks of {}, budget {} runs per guess, box half-width {} → {} (log units), bounds ×/÷ as set.",
            job.psi.block, job.psi.budget, job.psi.initial_width, job.psi.min_width
        ));
    }
    if matches!(job.method, Method::Enkf | Method::EnkfLm) {
        let e = &job.enkf;
        stages.push(format!(
            "EnKF: {} members, {} cycle{} of the target assimilated, an analysis every {} steps, inflation {}, τ {}.",
            e.members,
            e.cycles,
            if e.cycles == 1 { "" } else { "s" },
            e.every,
            e.inflation,
            e.tau
        ));
    }
    if matches!(job.method, Method::PsiLm | Method::EnkfLm) {
        stages.push(format!(
            "LM: `{}` Jacobian{}, at most {} iterations.",
            job.lm.jacobian.name(),
            // The step is that of the difference stencils; the dual schemes take none.
            if job.lm.jacobian.is_dual() {
                String::new()
            } else {
                format!(", step {} in log-parameters", job.lm.step)
            },
            job.lm.max_iterations
        ));
    }
    writeln!(md, "{}\n", stages.join(" ")).unwrap();

    Ok(md)
}

/// Table 1: the spread of the pulsatility indices over the initial guesses.
fn pi_spread_section(study: &Study) -> String {
    let job = &study.job;
    let mut md = String::new();
    if !study.pi_spread.is_empty() {
        writeln!(md, "## Initial guesses (Table 1)\n").unwrap();
        writeln!(md, "% change of the pulsatility index of each observed Doppler site over the {} guesses, relative to the target.\n", job.starts.len()).unwrap();
        md.push_str("| site | E[X] | σ | 100·σ/E[X] |\n|---|---:|---:|---:|\n");
        for r in &study.pi_spread {
            writeln!(
                md,
                "| {} | {} | {} | {} |",
                r.site,
                fmt(r.mean),
                fmt(r.sd),
                fmt(r.cv)
            )
            .unwrap();
        }
        md.push('\n');
    }

    md
}

/// Every stage of every guess, one row each.
fn runs_section(study: &Study) -> String {
    let mut md = String::new();
    writeln!(md, "## Runs\n").unwrap();
    md.push_str("| guess | method | objective | runs | s | iterations | stopped by |\n|---:|---|---:|---:|---:|---:|---|\n");
    for r in &study.runs {
        writeln!(
            md,
            "| {} | {} | {:.3e} | {} | {:.1} | {} | {} |",
            r.guess,
            r.method.name(),
            r.objective,
            r.evaluations,
            r.seconds,
            r.iterations,
            r.termination
        )
        .unwrap();
    }
    md.push_str(
        "\nAll estimates: [runs.csv](runs.csv); everything: [results.json](results.json).\n\n",
    );

    md
}

/// Against a known truth: the key parameters (Tables 3–4), the minimum-variance pick, and
/// the figures of spread and key errors (params.csv, spread.svg, key_errors.svg).
fn truth_section(files: &Files<'_>, study: &Study, truth: &ParameterSet) -> Result<String, String> {
    let job = &study.job;
    let mut md = String::new();
    let stats = method_stats(&study.runs, truth);
    files.write("params.csv", &params_csv(&stats))?;
    writeln!(md, "## Key parameters (Tables 3–4)\n").unwrap();
    writeln!(md, "x̄: mean over the guesses of the signed % difference from the truth; σ: 100·sd/mean of the estimates. Average: mean |x̄| and mean σ.\n").unwrap();
    md.push_str(&key_table(&stats, job.metric));
    md.push('\n');
    for m in &stats {
        writeln!(
            md,
            "- {}: mean |x̄| over the key parameters {:.2}%, largest {:.2}% ({}); over all {NUM_PARAMS}, largest |x̄| {:.2}%, largest single error {:.2}%.",
            m.method.label(job.metric),
            m.key_mean_abs_xbar,
            m.key_max_abs_xbar,
            m.key_max_param,
            m.all_max_abs_xbar,
            m.all_max_abs_error
        )
        .unwrap();
    }
    let pick = min_variance_pick(&stats);
    md.push_str("\nMinimum-variance pick (per parameter, the method with the smallest σ):\n\n| Parameter | method | x̄ | σ |\n|---|---|---:|---:|\n");
    for &i in &KEY_PARAMS {
        let (m, x, s) = pick[i];
        writeln!(
            md,
            "| {} | {} | {} | {} |",
            PARAM_NAMES[i],
            m.name(),
            fmt(x),
            fmt(s)
        )
        .unwrap();
    }
    writeln!(
        md,
        "\nAll {NUM_PARAMS} parameters: [params.csv](params.csv).\n"
    )
    .unwrap();

    truth_figures(files, study, &stats, &pick)?;
    md.push_str("## Figures\n\n");
    md.push_str(
        "- [fit.svg](fit.svg): fitted against target tracings, observed ones framed (Fig. 3)\n",
    );
    writeln!(
        md,
        "- [spread.svg](spread.svg): σ against |x̄| for the {NUM_PARAMS} parameters (Fig. 4)"
    )
    .unwrap();
    md.push_str(
        "- [key_errors.svg](key_errors.svg): x̄ of the key parameters by method (Figs. 5–6)\n",
    );
    md.push_str("- [sensitivity.svg](sensitivity.svg): % change of each PI for +1% of each parameter (Fig. 7)\n\n");
    md.push_str("![fit](fit.svg)\n\n![spread](spread.svg)\n\n![key errors](key_errors.svg)\n\n![sensitivity](sensitivity.svg)\n");
    Ok(md)
}

/// Fig. 4, spread against error (spread.svg), and Figs. 5–6, the key parameters' x̄ by
/// method with the minimum-variance pick (key_errors.svg).
fn truth_figures(
    files: &Files<'_>,
    study: &Study,
    stats: &[MethodStats],
    pick: &[(Method, f64, f64)],
) -> Result<(), String> {
    let job = &study.job;
    let spread: Vec<(String, Vec<(f64, f64)>)> = stats
        .iter()
        .map(|m| {
            (
                m.method.label(job.metric),
                m.params.iter().map(|p| (p.xbar, p.sigma)).collect(),
            )
        })
        .collect();
    files.write(
        "spread.svg",
        &figures::spread_svg(
            &format!(
                "Case {}: spread against error, {NUM_PARAMS} parameters",
                job.observed_label
            ),
            &spread,
        )?,
    )?;
    let names: Vec<&str> = KEY_PARAMS.iter().map(|&i| PARAM_NAMES[i]).collect();
    let mut series: Vec<(String, Vec<f64>)> = stats
        .iter()
        .map(|m| {
            (
                m.method.label(job.metric),
                KEY_PARAMS.iter().map(|&i| m.params[i].xbar).collect(),
            )
        })
        .collect();
    series.push((
        "min-variance pick".into(),
        KEY_PARAMS.iter().map(|&i| pick[i].1).collect(),
    ));
    files.write(
        "key_errors.svg",
        &figures::bars_svg(
            &format!(
                "Case {}: x̄ of the key parameters by method",
                job.observed_label
            ),
            &names,
            &series,
        )?,
    )?;
    Ok(())
}

/// The posterior of the best final run, and its intervals against the truth
/// (intervals.svg).
fn intervals_section(
    files: &Files<'_>,
    study: &Study,
    best: &RunResult,
    final_method: Method,
) -> Result<String, String> {
    let job = &study.job;
    let mut md = String::new();
    if let Some(Some(post)) = study
        .runs
        .iter()
        .position(|r| std::ptr::eq(r, best))
        .map(|k| study.posteriors.get(k).cloned().flatten())
    {
        md.push_str(&posterior_section(study, best, &post));
        if let Some(truth) = job.truth {
            let names: Vec<String> = post.params.iter().map(|p| p.name.clone()).collect();
            let ratio: Vec<(f64, f64, f64)> = post
                .params
                .iter()
                .map(|p| {
                    let t = truth.get(crate::model::params::index_of(&p.name).expect("own"));
                    (p.estimate / t, p.interval95[0] / t, p.interval95[1] / t)
                })
                .collect();
            files.write(
                "intervals.svg",
                &figures::intervals_svg(
                    &format!(
                        "Case {}: {} estimate of guess {} ± 95% interval, against the truth",
                        job.observed_label,
                        final_method.name(),
                        best.guess
                    ),
                    &names,
                    &ratio,
                )?,
            )?;
            md.push_str("![intervals](intervals.svg)\n\n");
        }
    }
    Ok(md)
}

/// Fig. 3, the best final estimate against the target (fit.svg), and Fig. 7, the PI
/// sensitivities (sensitivity.svg).
fn fit_figures(
    files: &Files<'_>,
    study: &Study,
    sim: &Simulator,
    best: &RunResult,
    final_method: Method,
) -> Result<(), String> {
    let job = &study.job;
    let runs = map_runs(sim, &[best.estimate], 1, &|t| t.clone());
    if let Ok(fit) = &runs[0] {
        let fitted: Vec<Vec<f64>> = (0..NUM_TRACINGS)
            .map(|i| fit.last_cycle(i).to_vec())
            .collect();
        // Recordings on the fit's clock: each shifted by the shift that fits it best.
        let targets = &job.objective.targets_on_run(fit);
        let truth_run = job
            .truth
            .and_then(|t| map_runs(sim, &[t], 1, &|t| t.clone()).pop()?.ok());
        let target: Vec<Option<Vec<f64>>> = (0..NUM_TRACINGS)
            .map(|i| {
                if let Some(j) = targets.observed.iter().position(|&o| o == i) {
                    Some(targets.values[j].clone())
                } else {
                    truth_run.as_ref().map(|t| t.last_cycle(i).to_vec())
                }
            })
            .collect();
        files.write(
            "fit.svg",
            &figures::fit_svg(
                &format!(
                    "Case {}: best {} fit (guess {}) against the target",
                    job.observed_label,
                    final_method.name(),
                    best.guess
                ),
                &target,
                &fitted,
                &targets.observed,
                job.sim.dt,
            )?,
        )?;
    }
    let at = job.truth.unwrap_or(best.estimate);
    if let Some(sens) = pi_sensitivity(&at, sim, study.threads) {
        let cols: Vec<&str> = SET_B.iter().map(|&i| TRACING_NAMES[i]).collect();
        files.write(
            "sensitivity.svg",
            &figures::heatmap_svg(
                "% change of the PI for +1% of each parameter",
                &PARAM_NAMES,
                &cols,
                &sens,
            )?,
        )?;
    }
    Ok(())
}

/// The EnKF's convergence (the first guess that has one): enkf_convergence.svg.
fn enkf_section(files: &Files<'_>, study: &Study) -> Result<String, String> {
    let job = &study.job;
    let mut md = String::new();
    // The EnKF's convergence (first guess that has one).
    if let Some((r, h)) = study
        .runs
        .iter()
        .find_map(|r| r.enkf.as_ref().map(|h| (r, h)))
    {
        let steps: Vec<f64> = h.history.iter().map(|s| s.step as f64).collect();
        let reference = job.truth.unwrap_or(r.estimate);
        let mut mean_err = Vec::new();
        let mut sd = Vec::new();
        for &i in KEY_PARAMS.iter() {
            let Some(j) = h.free.iter().position(|&f| f == i) else {
                continue;
            };
            let t = reference.get(i);
            mean_err.push((
                PARAM_NAMES[i].to_string(),
                h.history
                    .iter()
                    .map(|s| 100.0 * (s.mean[j] - t) / t)
                    .collect(),
            ));
            sd.push((
                PARAM_NAMES[i].to_string(),
                h.history.iter().map(|s| 100.0 * s.sd[j]).collect(),
            ));
        }
        if !mean_err.is_empty() {
            files.write(
                "enkf_convergence.svg",
                &figures::convergence_svg(
                    &format!(
                        "EnKF, guess {}: key parameters over the assimilation ({} members)",
                        r.guess, job.enkf.members
                    ),
                    &steps,
                    &mean_err,
                    &sd,
                )?,
            )?;
            md.push_str("\n## EnKF convergence\n\n");
            writeln!(
                md,
                "Ensemble mean against the {} and ensemble sd over the assimilation, guess {}: [enkf_convergence.svg](enkf_convergence.svg). Time split of that run: {}.\n\n![enkf](enkf_convergence.svg)",
                if job.truth.is_some() { "truth" } else { "final estimate" },
                r.guess,
                r.termination
            )
            .unwrap();
        }
    }
    Ok(md)
}

/// report.md's posterior section for the best run: noise model, intervals beside x̄ and σ,
/// coverage, identifiability verdicts and the weakest directions.
fn posterior_section(study: &Study, best: &RunResult, post: &Posterior) -> String {
    let mut md = String::from("\n## Posterior (Laplace approximation) and identifiability\n\n");
    md.push_str(&noise_model(study, best, post));
    md.push_str(&interval_table(study, best, post));
    md.push_str(&identifiability(study, post));
    md.push_str(&weakest_directions(post));
    md.push('\n');
    md
}

/// The noise model and prior of the objective, and the fit's χ² at the estimate.
fn noise_model(study: &Study, best: &RunResult, post: &Posterior) -> String {
    let job = &study.job;
    let mut md = String::new();
    match (&job.objective.sigma, &job.objective.prior) {
        (Some(sig), prior) => {
            let (lo, hi) = sig
                .iter()
                .fold((f64::INFINITY, 0.0f64), |(a, b), v| (a.min(*v), b.max(*v)));
            let s = if lo == hi {
                format!("{lo}")
            } else {
                format!("{lo}–{hi}")
            };
            writeln!(md, "Noise model: white noise of sd σ = {s} of each tracing's largest |value|; the objective is −2·log-likelihood{}.", match prior {
                Some(p) => format!(" plus a log-normal prior (sd {} log units, median the reference fetus unless set), i.e. −2·log-posterior", fmt_sd(&p.sd)),
                None => " (no prior)".into(),
            }).unwrap();
        }
        (None, _) => {
            md.push_str("No noise level σ was given: plain least squares, and the posterior takes the residuals' variance from the fit (s² = ‖r‖²/(n − p)). Intervals are then only as honest as that estimate; give `sigma` for a likelihood and a prior.\n");
        }
    }
    writeln!(
        md,
        "\nAt the estimate of guess {} ({}): data χ² = {:.4e} over n = {} residuals (χ²/n = {:.3}: ≈ 1 when σ is right and the fit reaches the noise). Posterior from the Gauss–Newton Hessian JᵀJ + prior precision in log-parameters, {}; interval = exp(log θ̂ ± 1.96·sd).\n",
        best.guess,
        best.method.name(),
        post.data_chi2,
        post.data_n,
        post.data_chi2 / post.data_n.max(1) as f64,
        match post.jacobian {
            Some(PosteriorJacobian::Central) =>
                format!("{} ({} runs)", PosteriorJacobian::Central.describe(), post.evaluations),
            Some(PosteriorJacobian::Exact) => PosteriorJacobian::Exact.describe(),
            None => format!("J from {} evaluations", post.evaluations),
        }
    )
    .unwrap();
    md
}

/// The key parameters' estimates and intervals, beside the truth, x̄ and σ when known.
fn interval_table(study: &Study, best: &RunResult, post: &Posterior) -> String {
    let job = &study.job;
    let mut md = String::new();
    let stats = job.truth.map(|t| method_stats(&study.runs, &t));
    let mstats = stats
        .as_ref()
        .and_then(|s| s.iter().find(|m| m.method == best.method));
    md.push_str("| Parameter | estimate | 95% interval | sd (log) |");
    if mstats.is_some() {
        md.push_str(" truth | in interval | x̄ | σ |");
    }
    if post.params.iter().any(|p| p.ensemble_sd_log.is_some()) {
        md.push_str(" EnKF ensemble sd (log) |");
    }
    md.push_str(" posterior/prior sd | verdict |\n|---|---:|---|---:|");
    if mstats.is_some() {
        md.push_str("---:|:---:|---:|---:|");
    }
    if post.params.iter().any(|p| p.ensemble_sd_log.is_some()) {
        md.push_str("---:|");
    }
    md.push_str("---:|---|\n");
    let shown: Vec<&crate::methods::posterior::ParamPosterior> = KEY_PARAMS
        .iter()
        .filter_map(|&k| post.params.iter().find(|p| p.name == PARAM_NAMES[k]))
        .collect();
    for p in &shown {
        let i = crate::model::params::index_of(&p.name).expect("own names");
        write!(
            md,
            "| {} | {:.4} | [{:.4}, {:.4}] | {:.3} |",
            p.name, p.estimate, p.interval95[0], p.interval95[1], p.sd_log
        )
        .unwrap();
        if let (Some(m), Some(t)) = (mstats, job.truth) {
            let tv = t.get(i);
            write!(
                md,
                " {:.4} | {} | {} | {} |",
                tv,
                if p.interval95[0] <= tv && tv <= p.interval95[1] {
                    "yes"
                } else {
                    "**no**"
                },
                fmt(m.params[i].xbar),
                fmt(m.params[i].sigma)
            )
            .unwrap();
        }
        if let Some(e) = p.ensemble_sd_log {
            write!(md, " {e:.3} |").unwrap();
        }
        writeln!(md, " {:.2} | {} |", p.ratio, p.verdict.label()).unwrap();
    }
    writeln!(md, "\nThe {} key parameters shown; all free parameters' intervals are in results.json (`interval95`, `sd_log`, `identifiability`). x̄ and σ are over the {} guesses of this method.\n", KEY_PARAMS.len(), job.starts.len()).unwrap();
    md
}

/// The coverage of the intervals (with a truth) and the verdicts per parameter.
fn identifiability(study: &Study, post: &Posterior) -> String {
    let job = &study.job;
    let mut md = String::new();
    let cov = coverage_by_method(study);
    if !cov.is_empty() {
        md.push_str("Coverage of the 95% intervals (free parameters × guesses whose interval holds the truth):\n\n");
        for (m, f, h, n) in &cov {
            writeln!(md, "- {}: {h}/{n} = {:.1}%", m.label(job.metric), 100.0 * f).unwrap();
        }
        md.push('\n');
    }
    use crate::methods::posterior::Verdict;
    let list = |v: Verdict| -> Vec<&str> {
        post.params
            .iter()
            .filter(|p| p.verdict == v)
            .map(|p| p.name.as_str())
            .collect()
    };
    let not = list(Verdict::NotIdentified);
    let weak = list(Verdict::WeaklyIdentified);
    let ok = list(Verdict::Identified);
    writeln!(md, "Identifiability (posterior sd / prior sd: < {} identified, < {} weakly identified, else not identified; against sd {} when the job has no prior):\n",
        crate::methods::posterior::IDENTIFIED, crate::methods::posterior::NOT_IDENTIFIED, crate::fit::prior::DEFAULT_SD_LOG).unwrap();
    writeln!(
        md,
        "- **Not identified by these tracings ({}):** {}",
        not.len(),
        if not.is_empty() {
            "none".into()
        } else {
            not.join(", ")
        }
    )
    .unwrap();
    writeln!(
        md,
        "- Weakly identified ({}): {}",
        weak.len(),
        if weak.is_empty() {
            "none".into()
        } else {
            weak.join(", ")
        }
    )
    .unwrap();
    writeln!(
        md,
        "- Identified ({}): {}\n",
        ok.len(),
        if ok.is_empty() {
            "none".into()
        } else {
            ok.join(", ")
        }
    )
    .unwrap();
    md
}

/// The parameter combinations the data separate least.
fn weakest_directions(post: &Posterior) -> String {
    let mut md = String::new();
    md.push_str("The parameter combinations the data separate least, in log-parameters, by their largest components: among the key parameters (eigenvectors of their marginal posterior precision, the other parameters integrated out), then over all free parameters (eigenvectors of the posterior precision with the smallest eigenvalues; with a prior, directions the tracings do not see at all tie at the prior's sd):\n\n| # | among | posterior sd along it (log) | combination |\n|---:|---|---:|---|\n");
    for (k, d) in post.weakest_key.iter().enumerate() {
        writeln!(
            md,
            "| {} | key {} | {:.3} | {} |",
            k + 1,
            KEY_PARAMS.len(),
            d.sd_log,
            d.describe()
        )
        .unwrap();
    }
    for (k, d) in post.weakest.iter().enumerate() {
        writeln!(
            md,
            "| {} | all free | {:.3} | {} |",
            k + 1,
            d.sd_log,
            d.describe()
        )
        .unwrap();
    }
    md
}

fn fmt_sd(sd: &[f64]) -> String {
    let (lo, hi) = sd
        .iter()
        .fold((f64::INFINITY, 0.0f64), |(a, b), v| (a.min(*v), b.max(*v)));
    if lo == hi {
        format!("{lo}")
    } else {
        format!("{lo}–{hi}")
    }
}

fn final_runs(runs: &[RunResult], m: Method) -> impl Iterator<Item = &RunResult> {
    runs.iter().filter(move |r| r.method == m)
}
