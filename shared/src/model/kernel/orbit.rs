//! The periodic orbit: the answer of `solver = "periodic"` (docs/MODEL.md, "Solvers").
//!
//! The one-cycle map x ↦ G(x) (one cardiac cycle of the integrator from state x at the
//! cycle's onset) is iterated from the fixed initial state with Anderson acceleration: the
//! next start state is the combination of the last few G(x_j), with coefficients summing to
//! one, whose residuals G(x_j) − x_j combine to the least one (in units of each state's range
//! over the cycle). Every G(x_j) has the initial state's blood volume (each step conserves
//! it), so the combination has it too: the orbit found is the one through that volume. The
//! search stops at the first cycle that changes no state by more than `tolerance` of its
//! range; that cycle, from its start, is the answer. All of it is plain IEEE arithmetic in a
//! fixed order on each run's own numbers, so a run in a batch gives the same bits as alone.

use super::*;

/// Default tolerance of the periodic solver: a cycle that changes no state by more than
/// this fraction of its range over the cycle is the orbit.
pub const DEFAULT_ORBIT_TOLERANCE: f64 = 1e-6;
/// Default cap on the cycles of a periodic solve.
pub const DEFAULT_ORBIT_MAX_CYCLES: u32 = 200;
/// The periodic solver's integrator, chosen by the convergence study (docs/MODEL.md,
/// `examples/orbit_convergence.rs`): Heun, whose order the valves' closing cuts to about
/// one, needs a step 8 times finer for the same error.
pub const PERIODIC_INTEGRATOR: Integrator = Integrator::Rk4;
/// The periodic solver's step, s (0.43 s in 860 steps): the coarsest studied whose
/// tracings are within 0.2% of their range of the Δt → 0 limit (0.13% at worst).
pub const PERIODIC_DT: f64 = 5e-4;

/// Past iterates Anderson's least squares combines (the newest and this many before it):
/// 10 takes the reference fetus to 10⁻⁶ in 15 cycles, 6 in 20, 3 in 24 (20 is no better).
const MEMORY: usize = 10;
/// A past difference whose part independent of the newer ones is below this fraction of its
/// norm is left out of the least squares (it adds nothing but ill-conditioning).
const DROP: f64 = 1e-10;

/// Anderson acceleration (type II, Walker & Ni 2011) of the fixed point x = G(x).
#[derive(Debug, Clone, Default)]
pub(crate) struct Anderson {
    /// The last iterates x_j and their images G(x_j), oldest first.
    xs: Vec<State>,
    gs: Vec<State>,
}

impl Anderson {
    /// Forgets the history: the next step is a plain iteration.
    pub(crate) fn reset(&mut self) {
        self.xs.clear();
        self.gs.clear();
    }

    /// The next iterate after `x`, whose image is `g`, with the residuals weighted by `w`:
    /// x⁺ = g − Σ γ_k ΔG_k, γ minimising |w·(f − Σ γ_k ΔF_k)| (f = g − x, ΔF and ΔG the
    /// differences of consecutive residuals and images), solved by modified Gram–Schmidt
    /// with the newest differences first. The valve flows are clamped at 0 as a step's are.
    pub(crate) fn next(&mut self, x: &State, g: &State, w: &State) -> State {
        if self.xs.len() == MEMORY + 1 {
            self.xs.remove(0);
            self.gs.remove(0);
        }
        self.xs.push(*x);
        self.gs.push(*g);
        let m = self.xs.len() - 1;
        if m == 0 {
            return *g;
        }
        let f = |j: usize| -> State { std::array::from_fn(|i| self.gs[j][i] - self.xs[j][i]) };
        let fs: Vec<State> = (0..=m).map(f).collect();
        // Weighted residual differences, newest first: column c is ΔF between iterates
        // m−1−c and m−c.
        let mut q: Vec<State> = (0..m)
            .map(|c| {
                let (a, b) = (m - 1 - c, m - c);
                std::array::from_fn(|i| w[i] * (fs[b][i] - fs[a][i]))
            })
            .collect();
        let dot = |a: &State, b: &State| {
            let mut s = 0.0;
            for i in 0..NUM_STATES {
                s += a[i] * b[i];
            }
            s
        };
        // R (upper triangular over the kept columns) and which columns are kept.
        let mut r = vec![vec![0.0; m]; m];
        let mut kept: Vec<usize> = Vec::with_capacity(m);
        for c in 0..m {
            let norm0 = dot(&q[c], &q[c]).sqrt();
            for &k in &kept {
                let rkc = dot(&q[k], &q[c]);
                r[k][c] = rkc;
                let qk = q[k];
                for i in 0..NUM_STATES {
                    q[c][i] -= rkc * qk[i];
                }
            }
            let norm = dot(&q[c], &q[c]).sqrt();
            // NaN is dropped too.
            let independent = norm > DROP * norm0;
            if !independent {
                continue;
            }
            r[c][c] = norm;
            for i in 0..NUM_STATES {
                q[c][i] /= norm;
            }
            kept.push(c);
        }
        let fw: State = std::array::from_fn(|i| w[i] * fs[m][i]);
        // γ = R⁻¹ Qᵀ f over the kept columns, by back substitution.
        let mut gamma = vec![0.0; m];
        for (a, &c) in kept.iter().enumerate().rev() {
            let mut v = dot(&q[c], &fw);
            for &k in &kept[a + 1..] {
                v -= r[c][k] * gamma[k];
            }
            gamma[c] = v / r[c][c];
        }
        let mut out = *g;
        for &c in &kept {
            let (a, b) = (m - 1 - c, m - c);
            for i in 0..NUM_STATES {
                out[i] -= gamma[c] * (self.gs[b][i] - self.gs[a][i]);
            }
        }
        clamp_valves(&mut out);
        if out.iter().all(|v| v.is_finite()) {
            out
        } else {
            self.reset();
            *g
        }
    }
}

/// The scale of each state over a recorded cycle (`data`: tracing-major, `samples` per
/// tracing): its range, at least 10⁻⁶ of its largest |value| and 10⁻¹² (a valve that never
/// opens has no range).
pub(crate) fn state_scales(data: &[f64], samples: usize) -> State {
    std::array::from_fn(|i| {
        let s = &data[i * samples..(i + 1) * samples];
        let mut lo = f64::INFINITY;
        let mut hi = f64::NEG_INFINITY;
        for &v in s {
            lo = lo.min(v);
            hi = hi.max(v);
        }
        let big = hi.abs().max(lo.abs());
        (hi - lo).max(1e-6 * big).max(1e-12)
    })
}

/// Where a periodic solve stands after one more cycle.
pub(crate) enum Progress {
    /// The cycle just integrated is the orbit.
    Converged,
    /// Go on from the new start state.
    Next,
    /// No orbit within the cycle cap.
    NoOrbit(Diverged),
}

/// The state of one periodic solve between cycles.
#[derive(Debug, Clone)]
pub(crate) struct OrbitSearch {
    pub(crate) x: State,
    /// Cycles integrated so far.
    pub(crate) cycles: u32,
    anderson: Anderson,
    /// Whether `x` is an extrapolation (not a state the integrator reached).
    extrapolated: bool,
}

impl OrbitSearch {
    pub(crate) fn new(x0: State) -> Self {
        Self {
            x: x0,
            cycles: 0,
            anderson: Anderson::default(),
            extrapolated: false,
        }
    }

    /// After a cycle from `self.x` ending at `end`, whose states were recorded in `data`.
    pub(crate) fn tell(
        &mut self,
        end: &State,
        data: &[f64],
        samples: usize,
        p: &Periodic,
        dt: f64,
    ) -> Progress {
        self.cycles += 1;
        let scale = state_scales(data, samples);
        let mut worst = (0, 0.0);
        for i in 0..NUM_STATES {
            let e = (end[i] - self.x[i]).abs() / scale[i];
            // NaN never passes: the cycle ended in bounds, so it cannot be NaN.
            if e > worst.1 {
                worst = (i, e);
            }
        }
        if worst.1 <= p.tolerance {
            return Progress::Converged;
        }
        if self.cycles >= p.max_cycles {
            let steps = self.cycles as usize * samples;
            return Progress::NoOrbit(Diverged {
                step: steps,
                time: steps as f64 * dt,
                variable: TRACING_NAMES[worst.0],
                value: worst.1,
                no_orbit: Some(NoOrbit {
                    cycles: self.cycles,
                    tolerance: p.tolerance,
                }),
            });
        }
        let w: State = std::array::from_fn(|i| 1.0 / scale[i]);
        let next = self.anderson.next(&self.x, end, &w);
        self.extrapolated = next != *end;
        self.x = next;
        Progress::Next
    }

    /// After a cycle from `self.x` that left the bounds: `true` when the search goes on
    /// from the last state the integrator reached (the start was an extrapolation), `false`
    /// when the run itself diverged.
    pub(crate) fn retreat(&mut self) -> bool {
        if !self.extrapolated {
            return false;
        }
        self.cycles += 1;
        // The newest image is the last state the integrator reached.
        let last = *self
            .anderson
            .gs
            .last()
            .expect("an extrapolation has a history");
        self.anderson.reset();
        self.x = last;
        self.extrapolated = false;
        true
    }
}

impl Simulator {
    /// The periodic orbit of `params` from `x0` (see the module's text): the cycle of
    /// `p`'s tolerance, recorded from its start; `cycles_to_orbit` counts every cycle
    /// integrated. A run that leaves the bounds is reported as [`Self::run`] reports it,
    /// steps numbered over all the cycles integrated; one that finds no orbit in
    /// `p.max_cycles` cycles as a [`Diverged`] with `no_orbit` set.
    pub(super) fn run_periodic(
        &self,
        params: &ParameterSet,
        p: &Periodic,
        x0: &State,
    ) -> Result<Tracings, Diverged> {
        let model = Model::new(params, self.config.dt);
        let n = self.act.steps_per_cycle();
        let mut data = vec![0.0; n * NUM_TRACINGS];
        let mut search = OrbitSearch::new(*x0);
        loop {
            let c = search.cycles as usize;
            if c >= p.max_cycles as usize {
                // Only after retreats: no cycle was left to converge in.
                let steps = c * n;
                return Err(Diverged {
                    step: steps,
                    time: steps as f64 * self.config.dt,
                    variable: TRACING_NAMES[0],
                    value: f64::INFINITY,
                    no_orbit: Some(NoOrbit {
                        cycles: search.cycles,
                        tolerance: p.tolerance,
                    }),
                });
            }
            let mut x = search.x;
            let result = {
                let mut sink = ScalarSink::new(&mut data, n);
                with_stepper!(self, &model, |step| self.cycles_alone(
                    &mut x,
                    &mut sink,
                    step,
                    c..c + 1,
                    c
                ))
            };
            if let Err((saved, first_step, phases)) = result {
                if search.retreat() {
                    continue;
                }
                return Err(self.locate_divergence(params, saved, first_step, phases));
            }
            match search.tell(&x, &data, n, p, self.config.dt) {
                Progress::Converged => {
                    let mut t = Tracings::new(self.config.dt, c * n, n, n, data, x);
                    t.cycles_to_orbit = Some(search.cycles);
                    return Ok(t);
                }
                Progress::Next => {}
                Progress::NoOrbit(d) => return Err(d),
            }
        }
    }

    /// [`Self::run_periodic`] of many parameter sets, `W::WIDTH` stepped together a cycle at a
    /// time: each lane carries one solve, and a lane whose solve ends takes the next set. Each
    /// lane's cycle is bit for bit its lone run's, and its acceleration is the same scalar
    /// code, so every result is the lone run's. A lane that leaves the bounds is solved again
    /// alone.
    #[inline(always)]
    pub(super) fn run_periodic_lanes<W: LaneVec + Bounded>(
        &self,
        params: &[ParameterSet],
        p: &Periodic,
    ) -> Vec<Result<Tracings, Diverged>> {
        let width = W::WIDTH;
        let n = self.act.steps_per_cycle();
        let total = n * NUM_TRACINGS;
        let x0 = initial_state();
        let mut out: Vec<Option<Result<Tracings, Diverged>>> = vec![None; params.len()];
        // Each lane's set (index into `params`) and search.
        let mut lanes: Vec<Option<(usize, OrbitSearch)>> = vec![None; width];
        let mut bufs: Vec<Vec<f64>> = (0..width).map(|_| vec![0.0; total]).collect();
        let mut queue = 0..params.len();
        loop {
            for lane in lanes.iter_mut() {
                if lane.is_none() {
                    *lane = queue.next().map(|k| (k, OrbitSearch::new(x0)));
                }
            }
            // Idle lanes repeat an active one; their results are dropped.
            let Some(active) = lanes.iter().flatten().next().map(|(k, s)| (*k, s.x)) else {
                break;
            };
            let set = |l: usize| lanes[l].as_ref().map_or(active.0, |(k, _)| *k);
            let start = |l: usize| lanes[l].as_ref().map_or(active.1, |(_, s)| s.x);
            let model =
                Model::<W>::build(|i| W::from_fn(|l| params[set(l)].get(i)), self.config.dt);
            let starts: Vec<State> = (0..width).map(start).collect();
            let mut x: [W; NUM_STATES] = std::array::from_fn(|i| W::from_fn(|l| starts[l][i]));
            let mut retired = 0u32;
            {
                let data = bufs
                    .iter_mut()
                    .map(|b| {
                        let s: &mut [f64] = &mut b[..];
                        let ptr = s.as_mut_ptr().cast::<MaybeUninit<f64>>();
                        // SAFETY: f64 and MaybeUninit<f64> have the same layout, and the
                        // slice is borrowed mutably for the sink's life only.
                        unsafe { std::slice::from_raw_parts_mut(ptr, s.len()) }
                    })
                    .collect();
                let mut sink = LaneSink::<W>::new(data, n);
                let result = with_stepper!(self, &model, |step| self.integrate_cycles(
                    &mut x,
                    &mut sink,
                    step,
                    &mut retired,
                    0..1,
                    0
                ));
                debug_assert!(result.is_ok(), "a batch retires lanes instead of stopping");
            }
            let finals: Vec<[f64; MAX_WIDTH]> = x
                .iter()
                .map(|v| {
                    let mut a = [0.0; MAX_WIDTH];
                    v.store(&mut a);
                    a
                })
                .collect();
            for l in 0..width {
                let Some((k, search)) = lanes[l].as_mut() else {
                    continue;
                };
                let k = *k;
                if retired & (1 << l) != 0 {
                    out[k] = Some(self.run_periodic(&params[k], p, &x0));
                    lanes[l] = None;
                    continue;
                }
                let end: State = std::array::from_fn(|i| finals[i][l]);
                match search.tell(&end, &bufs[l], n, p, self.config.dt) {
                    Progress::Converged => {
                        let c = search.cycles as usize - 1;
                        let data = std::mem::replace(&mut bufs[l], vec![0.0; total]);
                        let mut t = Tracings::new(self.config.dt, c * n, n, n, data, end);
                        t.cycles_to_orbit = Some(search.cycles);
                        out[k] = Some(Ok(t));
                        lanes[l] = None;
                    }
                    Progress::Next => {}
                    Progress::NoOrbit(d) => {
                        out[k] = Some(Err(d));
                        lanes[l] = None;
                    }
                }
            }
        }
        out.into_iter()
            .map(|r| r.expect("every set is solved"))
            .collect()
    }
}
