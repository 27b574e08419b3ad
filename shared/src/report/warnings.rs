//! What a reader must know before the tables: recordings that do not fit, a fit that fails
//! its χ² test (and the intervals widened for it), a posterior with several modes, and
//! guesses that stopped at LM's budget. report.md lists them first; results.json carries
//! them as `warnings`.

use std::fmt::Write as _;

use serde::Serialize;

use crate::PARAM_NAMES;
use crate::methods::misfit::MISFIT_P;
use crate::methods::posterior::Posterior;
use crate::methods::study::RunResult;
use crate::model::params::KEY_PARAMS;
use crate::report::study::Study;

/// The χ²(1) quantile at 0.99: two minima whose objectives (−2·log-posterior) differ by
/// more than this are distinct modes.
pub const MODE_GAP: f64 = 6.634_896_601_021_214;

/// One warning: a short kind and the sentence.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Warning {
    /// `misfit`, `fit`, `modes`, `numerics` or `budget`.
    pub kind: &'static str,
    /// The recording or tracing it names, when it names one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tracing: Option<String>,
    pub message: String,
}

/// The final stage's runs, best first.
fn final_runs(study: &Study) -> Vec<(usize, &RunResult)> {
    let last = *study
        .job
        .method
        .stages()
        .last()
        .expect("one stage at least");
    let mut runs: Vec<(usize, &RunResult)> = study
        .runs
        .iter()
        .enumerate()
        .filter(|(_, r)| r.method == last)
        .collect();
    runs.sort_by(|a, b| a.1.objective.total_cmp(&b.1.objective));
    runs
}

/// The posterior at the best final estimate.
pub fn best_posterior(study: &Study) -> Option<&Posterior> {
    let (k, _) = *final_runs(study).first()?;
    study.posteriors.get(k)?.as_ref()
}

/// The key parameters of an estimate, compactly.
fn key_estimates(r: &RunResult) -> String {
    KEY_PARAMS
        .iter()
        .map(|&i| format!("{} {:.4}", PARAM_NAMES[i], r.estimate.get(i)))
        .collect::<Vec<_>>()
        .join(", ")
}

/// Every warning of a study, most important first.
pub fn warnings(study: &Study) -> Vec<Warning> {
    let mut out = Vec::new();
    let runs = final_runs(study);
    let post = best_posterior(study);
    if let Some(m) = post.and_then(|p| p.misfit.as_ref()) {
        for t in m.terms.iter().filter(|t| t.fails()) {
            out.push(Warning {
                kind: "misfit",
                tracing: Some(t.tracing.clone()),
                message: format!(
                    "{} ({}) does not fit: χ² {:.1} where the noise explains {:.1} (×{:.2}, p = {:.1e} < {MISFIT_P}). \
                     Its level, shape or timing disagrees with the model at the best estimate: \
                     check its vessel, diameter, angle and σ, or leave it out.",
                    t.tracing, t.kind, t.chi2, t.expected, t.ratio, t.p_value
                ),
            });
        }
        if m.overall.fails() {
            out.push(Warning {
                kind: "fit",
                tracing: None,
                message: if m.inflation > 1.0 {
                    format!(
                        "The fit as a whole fails its χ² test: χ² {:.1} where the noise explains {:.1} (p = {:.1e}). \
                         Every interval is widened by the misfit factor √(χ²/E) = {:.2}.",
                        m.overall.chi2, m.overall.expected, m.overall.p_value, m.inflation
                    )
                } else {
                    format!(
                        "The fit as a whole is closer than the noise allows: χ² {:.1} where {:.1} is expected (p = {:.1e}): \
                         σ may be too large.",
                        m.overall.chi2, m.overall.expected, m.overall.p_value
                    )
                },
            });
        }
    }
    if let Some(&(_, best)) = runs.first() {
        let gap = MODE_GAP
            * post
                .and_then(|p| p.misfit.as_ref())
                .map_or(1.0, |m| m.inflation.powi(2));
        let others: Vec<&RunResult> = runs
            .iter()
            .skip(1)
            .map(|(_, r)| *r)
            .filter(|r| r.objective - best.objective > gap)
            .collect();
        if !others.is_empty() {
            let mut m = format!(
                "The posterior has several modes: the guesses end in minima whose objectives differ by more than {gap:.2} \
                 (the χ² threshold); the best one is used. Minima:"
            );
            for r in std::iter::once(best).chain(others) {
                write!(
                    m,
                    " guess {} objective {:.2}{} ({});",
                    r.guess,
                    r.objective,
                    if r.termination.contains("budget") {
                        ", LM stopped at its budget"
                    } else {
                        ""
                    },
                    key_estimates(r)
                )
                .unwrap();
            }
            m.pop();
            m.push('.');
            out.push(Warning {
                kind: "modes",
                tracing: None,
                message: m,
            });
        }
    }
    let at_budget: Vec<String> = runs
        .iter()
        .filter(|(_, r)| r.termination.contains("budget"))
        .map(|(_, r)| r.guess.to_string())
        .collect();
    if let Some(n) = crate::report::study::best_numerics(study) {
        for (tracing, message) in n.warnings() {
            out.push(Warning {
                kind: "numerics",
                tracing: Some(tracing.to_string()),
                message: format!("{message}."),
            });
        }
    }
    if !at_budget.is_empty() {
        out.push(Warning {
            kind: "budget",
            tracing: None,
            message: format!(
                "LM stopped at its iteration budget in guess{} {}: those estimates may not be minima \
                 (raise lm.max_iterations).",
                if at_budget.len() == 1 { "" } else { "es" },
                at_budget.join(", ")
            ),
        });
    }
    out
}

/// report.md's first section: the warnings, or nothing.
pub fn section(study: &Study) -> String {
    let w = warnings(study);
    if w.is_empty() {
        return String::new();
    }
    let mut md = String::from("## Warnings\n\n");
    for x in &w {
        writeln!(md, "- **{}**: {}", x.kind, x.message).unwrap();
    }
    md.push('\n');
    md
}
