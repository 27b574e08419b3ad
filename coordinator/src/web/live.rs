//! The progress events of running jobs, kept per guess for the page: the stage in flight,
//! its fraction done and its best objective after each event (the objective over
//! iterations while a stage runs; a finished stage's trace comes from its stored result).

use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, Mutex};

use fetalfarm_shared::job::Method;
use tokio::sync::broadcast::error::RecvError;

use crate::farm::Farm;

/// Longest history kept per stage in flight.
const MAX_HISTORY: usize = 20_000;

/// The stage a guess is running, as its events tell.
#[derive(Debug, Clone)]
pub struct Stage {
    pub method: Method,
    pub fraction: f64,
    pub best: f64,
    /// Best objective after each event of this stage.
    pub history: Vec<f64>,
}

#[derive(Default)]
pub struct Live {
    jobs: Mutex<HashMap<String, BTreeMap<u32, Stage>>>,
}

impl Live {
    /// Starts following `farm`'s events.
    pub fn follow(farm: &Arc<Farm>) -> Arc<Self> {
        let live = Arc::new(Self::default());
        let mut rx = farm.events.subscribe();
        let weak = Arc::downgrade(&live);
        tokio::spawn(async move {
            loop {
                let ev = match rx.recv().await {
                    Ok(ev) => ev,
                    Err(RecvError::Lagged(_)) => continue,
                    Err(RecvError::Closed) => return,
                };
                let Some(live) = weak.upgrade() else { return };
                let mut g = live.jobs.lock().expect("no panics while held");
                if ev.job_finished {
                    g.remove(&ev.job_id);
                    continue;
                }
                let guesses = g.entry(ev.job_id.clone()).or_default();
                if ev.stage_finished {
                    guesses.remove(&ev.guess);
                    continue;
                }
                let st = guesses.entry(ev.guess).or_insert_with(|| Stage {
                    method: ev.method,
                    fraction: 0.0,
                    best: f64::INFINITY,
                    history: Vec::new(),
                });
                if st.method != ev.method {
                    st.method = ev.method;
                    st.history.clear();
                }
                st.fraction = ev.fraction;
                st.best = ev.best;
                if st.history.len() < MAX_HISTORY {
                    st.history.push(ev.best);
                }
            }
        });
        live
    }

    /// The stages in flight of a job, by guess.
    pub fn job(&self, id: &str) -> BTreeMap<u32, Stage> {
        self.jobs
            .lock()
            .expect("no panics while held")
            .get(id)
            .cloned()
            .unwrap_or_default()
    }
}
