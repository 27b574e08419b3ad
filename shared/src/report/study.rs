//! The files of a finished study: `report.md` (tables like the paper's, figures linked),
//! `results.json`, CSVs and SVG figures.

use std::fmt::Write as _;
use std::path::Path;

use serde::Serialize;

use crate::fit::evaluator::map_runs;
use crate::fit::guesses::{PiSpread, pi_spread};
use crate::fit::observation::SET_B;
use crate::job::{Job, Method};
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
}

/// `results.json`.
pub fn results_json(study: &Study) -> String {
    let job = &study.job;
    let stats = job.truth.map(|t| method_stats(&study.runs, &t));
    let runs: Vec<RunJson> = study
        .runs
        .iter()
        .map(|r| RunJson {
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
        })
        .collect();
    let v = serde_json::json!({
        "job": {
            "name": job.name,
            "case": job.observed_label,
            "method": job.method.name(),
            "metric": job.metric,
            "guesses": job.starts.len(),
            "seed": job.seed,
            "observed": job.objective.targets.names(),
            "cycles": job.sim.cycles,
            "dt": job.sim.dt,
            "psi": job.psi,
            "lm": job.lm,
        },
        "truth": job.truth,
        "wall_seconds": study.wall_seconds,
        "threads": study.threads,
        "pi_spread": study.pi_spread,
        "runs": runs,
        "stats": stats,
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

/// Writes the report files into `dir`.
pub fn write_study(dir: &Path, study: &Study) -> Result<(), String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("cannot create {}: {e}", dir.display()))?;
    let write = |name: &str, body: &str| {
        let p = dir.join(name);
        write_atomic(&p, body.as_bytes()).map_err(|e| format!("cannot write {}: {e}", p.display()))
    };
    let job = &study.job;
    let sim = Simulator::new(job.sim).map_err(|e| e.to_string())?;
    write("results.json", &results_json(study))?;
    write("runs.csv", &runs_csv(&study.runs))?;

    let final_method = *job.method.stages().last().expect("one stage at least");
    let best = study
        .runs
        .iter()
        .filter(|r| r.method == final_method)
        .min_by(|a, b| a.objective.total_cmp(&b.objective));

    let mut md = String::new();
    writeln!(md, "# fetalfarm study: {}\n", job.name).unwrap();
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
    writeln!(md, "PSI: blocks of {}, budget {} runs per guess, box half-width {} → {} (log units), bounds ×/÷ as set. LM: {:?} Jacobian, step {}, at most {} iterations.\n",
        job.psi.block, job.psi.budget, job.psi.initial_width, job.psi.min_width, job.lm.jacobian, job.lm.step, job.lm.max_iterations).unwrap();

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

    if let Some(truth) = job.truth {
        let stats = method_stats(&study.runs, &truth);
        write("params.csv", &params_csv(&stats))?;
        writeln!(md, "## Key parameters (Tables 3–4)\n").unwrap();
        writeln!(md, "x̄: mean over the guesses of the signed % difference from the truth; σ: 100·sd/mean of the estimates. Average: mean |x̄| and mean σ.\n").unwrap();
        md.push_str(&key_table(&stats, job.metric));
        md.push('\n');
        for m in &stats {
            writeln!(
                md,
                "- {}: mean |x̄| over the key parameters {:.2}%, largest {:.2}% ({}); over all 72, largest |x̄| {:.2}%, largest single error {:.2}%.",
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
        md.push_str("\nAll 72 parameters: [params.csv](params.csv).\n\n");

        let spread: Vec<(String, Vec<(f64, f64)>)> = stats
            .iter()
            .map(|m| {
                (
                    m.method.label(job.metric),
                    m.params.iter().map(|p| (p.xbar, p.sigma)).collect(),
                )
            })
            .collect();
        write(
            "spread.svg",
            &figures::spread_svg(
                &format!(
                    "Case {}: spread against error, 72 parameters",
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
        write(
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
        md.push_str("## Figures\n\n");
        md.push_str(
            "- [fit.svg](fit.svg): fitted against target tracings, observed ones framed (Fig. 3)\n",
        );
        md.push_str("- [spread.svg](spread.svg): σ against |x̄| for the 72 parameters (Fig. 4)\n");
        md.push_str(
            "- [key_errors.svg](key_errors.svg): x̄ of the key parameters by method (Figs. 5–6)\n",
        );
        md.push_str("- [sensitivity.svg](sensitivity.svg): % change of each PI for +1% of each parameter (Fig. 7)\n\n");
        md.push_str("![fit](fit.svg)\n\n![spread](spread.svg)\n\n![key errors](key_errors.svg)\n\n![sensitivity](sensitivity.svg)\n");
    } else {
        md.push_str("## Figures\n\n- [fit.svg](fit.svg): fitted against target tracings (Fig. 3)\n- [sensitivity.svg](sensitivity.svg): PI sensitivity at the best estimate (Fig. 7)\n\n![fit](fit.svg)\n");
    }

    // Fig. 3: the best final estimate against the target.
    if let Some(best) = best {
        let runs = map_runs(&sim, &[best.estimate], 1, &|t| t.clone());
        if let Ok(fit) = &runs[0] {
            let fitted: Vec<Vec<f64>> = (0..NUM_TRACINGS)
                .map(|i| fit.last_cycle(i).to_vec())
                .collect();
            let targets = &job.objective.targets;
            let truth_run = job
                .truth
                .and_then(|t| map_runs(&sim, &[t], 1, &|t| t.clone()).pop()?.ok());
            let target: Vec<Option<Vec<f64>>> = (0..NUM_TRACINGS)
                .map(|i| {
                    if let Some(j) = targets.observed.iter().position(|&o| o == i) {
                        Some(targets.values[j].clone())
                    } else {
                        truth_run.as_ref().map(|t| t.last_cycle(i).to_vec())
                    }
                })
                .collect();
            write(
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
        if let Some(sens) = pi_sensitivity(&at, &sim, study.threads) {
            let cols: Vec<&str> = SET_B.iter().map(|&i| TRACING_NAMES[i]).collect();
            write(
                "sensitivity.svg",
                &figures::heatmap_svg(
                    "% change of the PI for +1% of each parameter",
                    &PARAM_NAMES,
                    &cols,
                    &sens,
                )?,
            )?;
        }
    }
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
            write(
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
    write("report.md", &md)?;
    Ok(())
}

fn final_runs(runs: &[RunResult], m: Method) -> impl Iterator<Item = &RunResult> {
    runs.iter().filter(move |r| r.method == m)
}
