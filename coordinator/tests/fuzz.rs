//! Property-based fuzzing of what a coordinator takes from outside: a job as `Submit`
//! brings it (spec, truth and targets, through the farm's own intake), the tokens file, and a
//! worker's answer (the checker of every answer, and the CBOR of a stage's result). Random
//! input and structure-aware mutations of valid input (`shared/tests/mutate`), a fixed count
//! of cases from a fixed seed; nothing may panic, a refusal is an error that quotes at most a
//! short excerpt (docs/SECURITY.md), a bad answer is refused and a correct one accepted. The
//! counts and the time they take are in docs/FARM.md, "Fuzzing".

#[macro_use]
#[path = "../../shared/tests/mutate/mod.rs"]
mod mutate;

use std::sync::Arc;

use fetalfarm_coordinator::farm::auth::{Tokens, check_token, check_user};
use fetalfarm_coordinator::farm::driver::FarmError;
use fetalfarm_coordinator::farm::scheduler::{TaskOutput, TaskSpec};
use fetalfarm_coordinator::farm::store::Store;
use fetalfarm_coordinator::farm::{Farm, FarmConfig};
use fetalfarm_shared::job::Method;
use fetalfarm_shared::limits::MAX_ERROR_CHARS;
use fetalfarm_shared::methods::enkf::{EnkfOutcome, EnkfSnapshot};
use fetalfarm_shared::methods::study::RunResult;
use fetalfarm_shared::{NUM_PARAMS, ParameterSet, codec};
use proptest::prelude::*;
use proptest::sample::Index;
use proptest::test_runner::TestCaseError;

use mutate::{check_bounded, fuzz, input};

// Cases per target (docs/FARM.md, "Fuzzing").
const JOB_INTAKE_CASES: u32 = 3_000;
const TOKENS_FILE_CASES: u32 = 12_000;
const TOKEN_CASES: u32 = 10_000;
const ANSWER_CASES: u32 = 30_000;
const ANSWER_CBOR_CASES: u32 = 6_000;

// ---- Job intake ----

const SCANNER_JOB: &str = include_str!("../../examples/scanner/job.toml");
const PATIENT: &str = include_str!("../../examples/scanner/patient.toml");

/// The scanner example as a client ships it: each recording's content inside the spec.
fn shipped_scanner_job() -> String {
    let mut out = String::new();
    for line in SCANNER_JOB.lines() {
        out.push_str(line);
        out.push('\n');
        if let Some(file) = line
            .strip_prefix("file = \"")
            .and_then(|l| l.strip_suffix('"'))
        {
            let path = format!("{}/../examples/scanner/{file}", env!("CARGO_MANIFEST_DIR"));
            let csv = std::fs::read_to_string(path).unwrap();
            // Two and a half beats of each, to keep the cases quick.
            let csv: Vec<&str> = csv.lines().take(200).collect();
            out.push_str(&format!("content = \"\"\"\n{}\n\"\"\"\n", csv.join("\n")));
        }
    }
    out
}

/// Valid jobs as a Submit brings them: (spec, truth, targets).
fn job_bases() -> Vec<(String, Option<String>, Option<String>)> {
    let small = |extra: &str| {
        format!(
            "name = \"fuzz\"\ncase = \"B\"\nmethod = \"psi+lm\"\nguesses = 2\nseed = 3\n\
             free = [\"R_PLAC\", \"C_PLAC\", \"E_sysL\"]\nbounds_factor = 4.0\n{extra}\
             [psi]\nbudget = 400\nblock = 40\n\n[lm]\nmax_iterations = 10\n"
        )
    };
    let targets = {
        let run = fetalfarm_shared::model::simulate(
            &ParameterSet::reference(),
            &fetalfarm_shared::SimConfig::default(),
        )
        .unwrap();
        let cols = ["Q_AA", "p_UV", "Q_APOL"];
        let idx: Vec<usize> = cols
            .iter()
            .map(|c| {
                fetalfarm_shared::TRACING_NAMES
                    .iter()
                    .position(|n| n == c)
                    .unwrap()
            })
            .collect();
        let mut s = format!("t,{}\n", cols.join(","));
        for k in (0..run.samples).step_by(2) {
            s.push_str(&format!("{}", run.time(k)));
            for &i in &idx {
                s.push_str(&format!(",{}", run.series(i)[k]));
            }
            s.push('\n');
        }
        s
    };
    vec![
        (
            small(
                "noise = 0.01\nsigma = 0.02\n\n[sigma_tracing]\nQ_AA = 0.05\n\n[bounds]\nR_PLAC = [1.0, 20.0]\n\n",
            ),
            None,
            None,
        ),
        (
            small("truth = \"patient.toml\"\nmetric = \"fft\"\nprior = \"none\"\n"),
            Some(PATIENT.to_string()),
            None,
        ),
        (
            "case = \"A\"\nmethod = \"enkf\"\nguesses = 1\nfree = [\"R_PLAC\", \"R_UA\"]\n\n\
             [enkf]\nmembers = 20\ncycles = 5\n"
                .to_string(),
            None,
            None,
        ),
        (
            "targets = \"targets.csv\"\nmethod = \"psi\"\nguesses = 1\n\
             free = [\"R_PLAC\"]\nsigma = 0.05\n\n[psi]\nbudget = 100\nblock = 20\n"
                .to_string(),
            None,
            Some(targets),
        ),
        (shipped_scanner_job(), Some(PATIENT.to_string()), None),
    ]
}

/// A mutated job: the spec mutated, or its truth, or its targets.
fn job_input() -> impl Strategy<Value = (String, Option<String>, Option<String>)> {
    let bases = Arc::new(job_bases());
    let specs: Vec<String> = bases.iter().map(|b| b.0.clone()).collect();
    let truths = vec![PATIENT.to_string()];
    let targets: Vec<String> = bases.iter().filter_map(|b| b.2.clone()).collect();
    let n = bases.len();
    let b1 = bases.clone();
    let b2 = bases.clone();
    prop_oneof![
        6 => (0..n, input(specs, 5, 6)).prop_map(move |(k, s)| (s, b1[k].1.clone(), b1[k].2.clone())),
        1 => (0..n, input(truths, 4, 6)).prop_map(move |(k, t)| (b2[k].0.clone(), Some(t), b2[k].2.clone())),
        1 => input(targets, 4, 6).prop_map(move |t| (bases[3].0.clone(), None, Some(t))),
    ]
}

/// A farm on a fresh store whose quota of running jobs is 0: every job that passes the
/// intake's checks is resolved in full and then refused for the quota, so nothing runs.
fn farm(dir: &std::path::Path) -> Arc<Farm> {
    let store = Store::open(&dir.join("fuzz.db")).unwrap();
    Farm::start(
        store,
        FarmConfig {
            max_running_jobs: Some(0),
            integrity_check: None,
            ..FarmConfig::default()
        },
    )
}

#[test]
fn job_intake() {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let _in = rt.enter();
    let dir = tempfile::tempdir().unwrap();
    let farm = farm(dir.path());
    for (k, (spec, truth, targets)) in job_bases().iter().enumerate() {
        match farm.submit_as("fuzzer", spec, truth.as_deref(), targets.as_deref()) {
            Err(FarmError::Quota { .. }) => {}
            other => panic!(
                "base job {k} is not accepted: {:?}",
                other.map_err(|e| e.to_string())
            ),
        }
    }
    let accepted = std::sync::atomic::AtomicUsize::new(0);
    fuzz(
        "job_intake",
        JOB_INTAKE_CASES,
        job_input(),
        |(spec, truth, targets)| {
            match farm.submit_as("fuzzer", &spec, truth.as_deref(), targets.as_deref()) {
                Ok(id) => {
                    return Err(TestCaseError::fail(format!(
                        "job {id} stored past a quota of 0"
                    )));
                }
                Err(FarmError::Quota { .. }) => {
                    accepted.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                }
                Err(e @ (FarmError::TooLarge { .. } | FarmError::Spec(_) | FarmError::Job(_))) => {
                    let status = tonic::Status::from(e);
                    check!(
                        status.code() == tonic::Code::InvalidArgument,
                        "refused as {:?}: {}",
                        status.code(),
                        status.message()
                    );
                    check!(!status.message().is_empty(), "a refusal without a message");
                    check_bounded(status.message(), MAX_ERROR_CHARS)?;
                }
                Err(e) => return Err(TestCaseError::fail(format!("not the request's fault: {e}"))),
            }
            Ok(())
        },
    );
    eprintln!(
        "job_intake: {} of the cases resolved in full and accepted (then held by the quota)",
        accepted.into_inner()
    );
    assert_eq!(farm.store.jobs().unwrap().len(), 0, "no job is stored");
}

// ---- Tokens ----

const TOKENS: [&str; 4] = [
    "9f8e4c2a7b1d6e3f0a5c8b2d4e7f1a3c",
    "Zq8v3LkP0wXr7TnB5yHc2MdJ9sFa4GeU",
    "3b7d1f9a5c2e8b4d6f0a1c3e5b7d9f2a8c4e6b0d",
    "mN4pQ7rS1tU8vW2xY5zA9bC3dE6fG0hJ",
];

fn tokens_bases() -> Vec<String> {
    vec![
        format!(
            "# the farm's users\n[[token]]\nuser = \"ana\"\nrole = \"researcher\"\ntoken = \"{}\"\n\n\
             [[token]]\nuser = \"root@lab\"\nrole = \"admin\"\ntoken = \"{}\"\n\n\
             [[token]]\nuser = \"node-1.worker\"\nrole = \"worker\"\ntoken = \"{}\"\n",
            TOKENS[0], TOKENS[1], TOKENS[2]
        ),
        format!(
            "token = [\n  {{ user = \"ana\", role = \"researcher\", token = '{}' }},\n  \
             {{ user = \"ana\", role = \"admin\", token = \"{}\" }},\n]\n",
            TOKENS[3], TOKENS[0]
        ),
    ]
}

/// Whether `msg` holds a token of the input, or a long piece of one.
fn echoes_a_token(msg: &str) -> Option<&'static str> {
    TOKENS
        .iter()
        .find(|t| {
            t.as_bytes()
                .chunks(12)
                .any(|c| msg.contains(std::str::from_utf8(c).unwrap()))
        })
        .copied()
}

#[test]
fn tokens_file() {
    fuzz(
        "tokens_file",
        TOKENS_FILE_CASES,
        input(tokens_bases(), 5, 4),
        |text| {
            match Tokens::parse(&text, "tokens.toml") {
                Ok(t) => {
                    let users = t.users();
                    check!(!users.is_empty(), "a tokens file of no users accepted");
                    for (u, _) in &users {
                        check!(check_user(u).is_ok(), "user `{u}` accepted");
                    }
                    check!(
                        t.clients_need_token() && t.workers_need_token(),
                        "a tokens file left a side open"
                    );
                }
                Err(e) => {
                    let msg = format!("{e:#}");
                    check!(!msg.is_empty(), "a refusal without a message");
                    if let Some(t) = echoes_a_token(&msg) {
                        return Err(TestCaseError::fail(format!(
                            "the refusal quotes the token {t}: {msg}"
                        )));
                    }
                }
            }
            Ok(())
        },
    );
}

#[test]
fn token_strength() {
    let token = prop_oneof![
        1 => any::<String>(),
        2 => "[0-9a-f]{0,80}",
        1 => "[ -~]{0,40}",
        1 => input(TOKENS.iter().map(|t| t.to_string()).collect(), 3, 4),
    ];
    fuzz("token_strength", TOKEN_CASES, token, |t| {
        if check_token("the token", &t).is_ok() {
            check!(t.len() >= 16, "a token of {} bytes accepted", t.len());
            check!(
                !t.chars().any(|c| c.is_whitespace() || c.is_control()),
                "a token with white space accepted"
            );
            check!(
                fetalfarm_coordinator::farm::auth::token_bits(&t) >= 64.0,
                "a weak token accepted"
            );
        }
        Ok(())
    });
}

// ---- Workers' answers ----

const METHODS: [Method; 4] = [Method::Psi, Method::PsiLm, Method::Enkf, Method::EnkfLm];

/// A task of every kind, with sizes.
fn task() -> impl Strategy<Value = TaskSpec> {
    let point = || Just(ParameterSet::reference().values().to_vec());
    prop_oneof![
        (1usize..6).prop_map(|n| TaskSpec::Eval {
            context: "h".into(),
            params: ParameterSet::reference().values().repeat(n),
        }),
        (0u32..4, 0usize..4).prop_map(|(guess, m)| TaskSpec::Guess {
            context: "h".into(),
            task_json: vec![],
            guess,
            stage: METHODS[m],
        }),
        (1usize..5, 1usize..40).prop_map(|(n, residuals)| TaskSpec::Residuals {
            context: "h".into(),
            params: ParameterSet::reference().values().repeat(n),
            residuals,
        }),
        (1usize..4, 1usize..30).prop_map(|(columns, residuals)| TaskSpec::Stencil {
            context: "h".into(),
            params: ParameterSet::reference().values().repeat(columns * 2),
            centre: vec![0.5; residuals],
            steps: vec![0.01; columns * 2],
            h: 0.01,
            residuals,
        }),
        (
            point(),
            proptest::collection::vec(0u32..72, 1..9),
            1usize..30,
            any::<bool>()
        )
            .prop_map(|(point, free, residuals, orbit)| TaskSpec::Jacobian {
                context: "h".into(),
                point,
                free,
                residuals,
                orbit,
            }),
    ]
}

/// How many values a task's answer has, per the driver that uses it.
fn values_wanted(task: &TaskSpec) -> usize {
    match task {
        TaskSpec::Eval { params, .. } => params.len() / NUM_PARAMS,
        TaskSpec::Residuals {
            params, residuals, ..
        } => params.len() / NUM_PARAMS * residuals,
        TaskSpec::Stencil {
            steps, residuals, ..
        } => steps.len() / 2 * residuals,
        TaskSpec::Jacobian {
            free, residuals, ..
        } => (free.len() + 1) * residuals,
        TaskSpec::Guess { .. } => 0,
    }
}

/// A sound answer to `task`, made of `seed` values.
fn correct(task: &TaskSpec, seed: &[f64]) -> TaskOutput {
    let v = |n: usize| (0..n).map(|k| seed[k % seed.len()]).collect::<Vec<f64>>();
    match task {
        TaskSpec::Guess { guess, stage, .. } => {
            TaskOutput::Guess(Box::new(run_result(*guess, *stage)))
        }
        t => TaskOutput::Eval(v(values_wanted(t))),
    }
}

fn run_result(guess: u32, method: Method) -> RunResult {
    let enkf = matches!(method, Method::Enkf | Method::EnkfLm).then(|| {
        let free = vec![30usize, 53];
        Box::new(EnkfOutcome {
            estimate: ParameterSet::reference(),
            free: free.clone(),
            sd: vec![0.1, 0.2],
            history: (0..3)
                .map(|step| EnkfSnapshot {
                    step,
                    mean: free
                        .iter()
                        .map(|&i| ParameterSet::reference().get(i))
                        .collect(),
                    sd: vec![0.3, 0.2],
                })
                .collect(),
            evaluations: 100,
            forecast_seconds: 0.5,
            analysis_seconds: 0.1,
            diverged_members: 0,
        })
    });
    RunResult {
        method,
        guess,
        start: ParameterSet::reference(),
        estimate: ParameterSet::reference(),
        objective: 1.5,
        evaluations: 1000,
        seconds: 2.0,
        iterations: 10,
        termination: "budget".into(),
        trace: vec![3.0, 2.0, 1.5],
        enkf,
    }
}

/// One change to an answer.
#[derive(Debug, Clone)]
enum Change {
    /// The values' count changed by this much (at least to 0).
    Resize(i64),
    Empty,
    /// A value set to this.
    Value(Index, f64),
    /// The other kind of answer.
    OtherKind,
    Guess(u32),
    Stage(usize),
    Objective(f64),
    Trace(Index, f64),
    Seconds(f64),
    EnkfFree(Index, usize),
    EnkfShorter,
    EnkfSd(Index, f64),
    EnkfMean(Index, f64),
    Enkf(bool),
}

fn hostile_f64() -> impl Strategy<Value = f64> {
    prop_oneof![
        proptest::sample::select(vec![
            f64::NAN,
            -f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            -1.0,
            -0.0,
            0.0,
            -f64::MIN_POSITIVE,
            f64::MIN_POSITIVE,
            5e-324,
            f64::MAX,
            f64::MIN,
            1.0,
        ]),
        any::<f64>(),
    ]
}

fn change() -> impl Strategy<Value = Change> {
    prop_oneof![
        3 => (-70i64..70).prop_map(Change::Resize),
        1 => Just(Change::Empty),
        4 => (any::<Index>(), hostile_f64()).prop_map(|(i, v)| Change::Value(i, v)),
        1 => Just(Change::OtherKind),
        1 => (0u32..5).prop_map(Change::Guess),
        1 => (0usize..4).prop_map(Change::Stage),
        2 => hostile_f64().prop_map(Change::Objective),
        1 => (any::<Index>(), hostile_f64()).prop_map(|(i, v)| Change::Trace(i, v)),
        1 => hostile_f64().prop_map(Change::Seconds),
        1 => (any::<Index>(), 0usize..200).prop_map(|(i, f)| Change::EnkfFree(i, f)),
        1 => Just(Change::EnkfShorter),
        1 => (any::<Index>(), hostile_f64()).prop_map(|(i, v)| Change::EnkfSd(i, v)),
        1 => (any::<Index>(), hostile_f64()).prop_map(|(i, v)| Change::EnkfMean(i, v)),
        1 => any::<bool>().prop_map(Change::Enkf),
    ]
}

fn apply(out: TaskOutput, c: &Change) -> TaskOutput {
    match (out, c) {
        (TaskOutput::Eval(mut v), Change::Resize(d)) => {
            let n = (v.len() as i64 + d).max(0) as usize;
            v.resize(n, 0.25);
            TaskOutput::Eval(v)
        }
        (TaskOutput::Eval(_), Change::Empty) => TaskOutput::Eval(vec![]),
        (TaskOutput::Eval(mut v), Change::Value(i, x)) if !v.is_empty() => {
            let k = i.index(v.len());
            v[k] = *x;
            TaskOutput::Eval(v)
        }
        (TaskOutput::Eval(_), Change::OtherKind) => {
            TaskOutput::Guess(Box::new(run_result(0, Method::Psi)))
        }
        (TaskOutput::Guess(_), Change::OtherKind) => TaskOutput::Eval(vec![1.0]),
        (TaskOutput::Guess(mut r), c) => {
            match c {
                Change::Guess(g) => r.guess = *g,
                Change::Stage(m) => r.method = METHODS[*m],
                Change::Objective(x) => r.objective = *x,
                Change::Trace(i, x) if !r.trace.is_empty() => {
                    let k = i.index(r.trace.len());
                    r.trace[k] = *x;
                }
                Change::Resize(d) => {
                    let n = (r.trace.len() as i64 + d).max(0) as usize;
                    r.trace.resize(n, 1.0);
                }
                Change::Seconds(x) => r.seconds = *x,
                Change::Enkf(on) => {
                    if *on && r.enkf.is_none() {
                        r.enkf = run_result(r.guess, Method::Enkf).enkf;
                    } else if !*on {
                        r.enkf = None;
                    }
                }
                c => {
                    if let Some(e) = r.enkf.as_mut() {
                        match c {
                            Change::EnkfFree(i, f) if !e.free.is_empty() => {
                                let k = i.index(e.free.len());
                                e.free[k] = *f;
                            }
                            Change::EnkfShorter => {
                                e.history[1].mean.pop();
                            }
                            Change::EnkfSd(i, x) if !e.sd.is_empty() => {
                                let k = i.index(e.sd.len());
                                e.sd[k] = *x;
                            }
                            Change::EnkfMean(i, x) => {
                                let k = i.index(e.history[2].mean.len().max(1));
                                if let Some(m) = e.history[2].mean.get_mut(k) {
                                    *m = *x;
                                }
                            }
                            _ => {}
                        }
                    }
                }
            }
            TaskOutput::Guess(r)
        }
        (out, _) => out,
    }
}

/// Whether `out` is a sound answer to `task`, by the rules of docs/SECURITY.md and what the
/// drivers use: the task's count of values (for an exact Jacobian, the residuals and one
/// column per parameter, or none for a diverged run); objectives ≥ 0 (+∞ is a diverged
/// run's), NaN residuals (diverged) but no infinite ones, finite Jacobians; a stage result
/// of the task's guess and stage, with finite positive parameters, a finite time, and an
/// EnKF outcome, if any, whose free parameters are parameters, once each, with a finite sd
/// and mean of each in every snapshot.
fn sound(task: &TaskSpec, out: &TaskOutput) -> bool {
    let objective = |v: f64| v >= 0.0;
    match (task, out) {
        (TaskSpec::Eval { .. }, TaskOutput::Eval(v)) => {
            v.len() == values_wanted(task) && v.iter().all(|x| objective(*x))
        }
        (TaskSpec::Residuals { .. }, TaskOutput::Eval(v)) => {
            v.len() == values_wanted(task) && !v.iter().any(|x| x.is_infinite())
        }
        (TaskSpec::Stencil { .. }, TaskOutput::Eval(v)) => {
            v.len() == values_wanted(task) && v.iter().all(|x| x.is_finite())
        }
        (TaskSpec::Jacobian { .. }, TaskOutput::Eval(v)) => {
            (v.is_empty() || v.len() == values_wanted(task)) && v.iter().all(|x| x.is_finite())
        }
        (TaskSpec::Guess { guess, stage, .. }, TaskOutput::Guess(r)) => {
            let enkf_ok = match &r.enkf {
                None => true,
                Some(e) => {
                    let n = e.free.len();
                    let mut free = e.free.clone();
                    free.sort_unstable();
                    free.dedup();
                    free.len() == n
                        && e.free.iter().all(|&i| i < NUM_PARAMS)
                        && e.sd.len() == n
                        && e.sd.iter().all(|x| x.is_finite() && *x >= 0.0)
                        && e.history.iter().all(|s| {
                            s.mean.len() == n
                                && s.sd.len() == n
                                && s.mean.iter().all(|x| x.is_finite() && *x > 0.0)
                                && s.sd.iter().all(|x| x.is_finite() && *x >= 0.0)
                        })
                }
            };
            r.guess == *guess
                && r.method == *stage
                && objective(r.objective)
                && r.trace.iter().all(|x| objective(*x))
                && r.seconds.is_finite()
                && r.seconds >= 0.0
                && enkf_ok
        }
        _ => false,
    }
}

#[test]
fn answer_checker() {
    let case = (
        task(),
        proptest::collection::vec(0.0f64..1e6, 1..8),
        proptest::collection::vec(change(), 0..4),
    );
    fuzz(
        "answer_checker",
        ANSWER_CASES,
        case,
        |(task, seed, changes)| {
            let good = correct(&task, &seed);
            check!(
                task.check_output(&good).is_ok(),
                "a correct answer refused: {:?}",
                task.check_output(&good)
            );
            let out = changes.iter().fold(good, apply);
            let want = sound(&task, &out);
            match task.check_output(&out) {
                Ok(()) => check!(want, "a bad answer accepted"),
                Err(why) => {
                    check!(!want, "a sound answer refused: {why}");
                    let msg = why.to_string();
                    check!(!msg.is_empty(), "a refusal without a message");
                    // A number in full is at most some 330 characters.
                    check!(
                        msg.chars().count() <= 1000,
                        "a refusal of {} characters",
                        msg.len()
                    );
                }
            }
            Ok(())
        },
    );
}

/// A stage's result as a worker sends it: CBOR, decoded by the codec, then checked.
#[test]
fn answer_cbor() {
    let bases: Vec<Vec<u8>> = METHODS
        .iter()
        .map(|&m| codec::to_bytes(&run_result(1, m)))
        .collect();
    let n = bases.len();
    let bytes = prop_oneof![
        3 => (0..n, proptest::collection::vec((any::<Index>(), any::<u8>(), 0u8..4), 1..6)).prop_map(
            move |(k, edits)| {
                let mut b = bases[k].clone();
                for (i, byte, how) in edits {
                    let at = i.index(b.len());
                    match how {
                        0 => b[at] = byte,
                        1 => b.insert(at, byte),
                        2 => {
                            b.remove(at);
                        }
                        _ => b.truncate(at),
                    }
                    if b.is_empty() {
                        b.push(byte);
                    }
                }
                b
            }
        ),
        1 => proptest::collection::vec(any::<u8>(), 0..300),
    ];
    fuzz(
        "answer_cbor",
        ANSWER_CBOR_CASES,
        (bytes, 0usize..4),
        |(b, m)| {
            let task = TaskSpec::Guess {
                context: "h".into(),
                task_json: vec![],
                guess: 1,
                stage: METHODS[m],
            };
            match codec::from_bytes::<RunResult>(&b, "result") {
                Ok(r) => {
                    let out = TaskOutput::Guess(Box::new(r));
                    let want = sound(&task, &out);
                    let got = task.check_output(&out);
                    check!(got.is_ok() == want, "checked {got:?}, sound: {want}");
                }
                Err(e) => check!(
                    !e.to_string().is_empty(),
                    "a decoding error without a message"
                ),
            }
            Ok(())
        },
    );
}

// ---- Found by the targets above ----

#[test]
fn an_exact_jacobian_of_the_wrong_size_is_refused() {
    let task = TaskSpec::Jacobian {
        context: "h".into(),
        point: ParameterSet::reference().values().to_vec(),
        free: vec![1, 2],
        residuals: 10,
        orbit: false,
    };
    // The residuals and two columns of 10, or nothing (the run diverged).
    task.check_output(&TaskOutput::Eval(vec![0.5; 30])).unwrap();
    task.check_output(&TaskOutput::Eval(vec![])).unwrap();
    // A multiple of the three vectors, but not of 10 residuals each: the driver takes
    // nothing but 30 values, so it must be refused here (and the task run elsewhere), not
    // fail the job there.
    for n in [3, 6, 27, 33, 60] {
        let e = task
            .check_output(&TaskOutput::Eval(vec![0.5; n]))
            .unwrap_err();
        assert!(e.to_string().contains("2 columns of 10"), "{n}: {e}");
    }
}

#[test]
fn an_enkf_outcome_that_does_not_match_its_parameters_is_refused() {
    let task = TaskSpec::Guess {
        context: "h".into(),
        task_json: vec![],
        guess: 1,
        stage: Method::Enkf,
    };
    let good = run_result(1, Method::Enkf);
    task.check_output(&TaskOutput::Guess(Box::new(good.clone())))
        .unwrap();
    // The report indexes the parameter names by `free` and each snapshot by its position.
    let bad: [fn(&mut EnkfOutcome); 6] = [
        |e| e.free[0] = 72,
        |e| e.free[1] = e.free[0],
        |e| {
            e.sd.pop();
        },
        |e| {
            e.history[1].mean.pop();
        },
        |e| e.history[2].sd[0] = f64::NAN,
        |e| e.history[0].mean[1] = f64::INFINITY,
    ];
    for (k, f) in bad.iter().enumerate() {
        let mut r = good.clone();
        f(r.enkf.as_mut().unwrap());
        let e = task
            .check_output(&TaskOutput::Guess(Box::new(r)))
            .unwrap_err();
        assert!(e.to_string().starts_with("the EnKF outcome"), "{k}: {e}");
    }
}

#[test]
fn a_misplaced_token_is_not_quoted_in_the_refusal() {
    let [a, b, ..] = TOKENS;
    let files = [
        // A token outside its table, and one given as a role.
        format!("# the farm's users\ntoken = \"{a}\"\n"),
        format!("[[token]]\nuser = \"ana\"\nrole = \"{a}\"\ntoken = \"{b}\"\n"),
        format!(
            "[[token]]\nuser = \"ana\"\nrole = 'admin'\ntoken = '{a}'\n[[token]]\nuser = \"bo\"\nrole = \"researcher\"\ntoken = [\"{b}\"]\n"
        ),
        // Numbers for tokens.
        "[[token]]\nuser = \"ana\"\nrole = \"admin\"\ntoken = 918273645546372819\n".to_string(),
        "[[token]]\nuser = \"ana\"\nrole = \"admin\"\ntoken = 9.18273645546372819e5\n".to_string(),
    ];
    for (k, f) in files.iter().enumerate() {
        let e = format!("{:#}", Tokens::parse(f, "tokens.toml").unwrap_err());
        assert!(e.starts_with("tokens.toml:"), "{k}: {e}");
        assert!(echoes_a_token(&e).is_none(), "{k}: {e}");
        for secret in ["91827364554637", "9.182736455"] {
            assert!(!e.contains(secret), "{k}: {e}");
        }
    }
    // What the parser says is kept, its own words too.
    let e = Tokens::parse("[[token]]\nuser = \"ana\"\nrole = \"admin\"\n", "t.toml").unwrap_err();
    assert!(e.to_string().contains("`token`"), "{e}");
}

#[test]
fn a_user_name_that_swallowed_a_token_is_not_quoted() {
    // `"""` opens a multi-line string: the user name runs on over the role and the token.
    let f = format!(
        "token = [\n  {{ user = \"ana\", role = \"admin\", token = '{}' }},\n  \
         {{ user = \"\"\", role = \"admin\", token = \"{}\" }},\n  \
         {{ user = \"\"\", role = \"admin\", token = \"{}\" }},\n]\n",
        TOKENS[3], TOKENS[0], TOKENS[0]
    );
    let e = format!("{:#}", Tokens::parse(&f, "tokens.toml").unwrap_err());
    assert!(e.starts_with("tokens.toml:3: user of "), "{e}");
    assert!(echoes_a_token(&e).is_none(), "{e}");
}
