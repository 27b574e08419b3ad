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
use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};

/// Default tolerance of the periodic solver: a cycle that changes no state by more than
/// this fraction of its range over the cycle is the orbit.
pub const DEFAULT_ORBIT_TOLERANCE: f64 = 1e-6;
/// Default cap on the cycles of a periodic solve.
pub const DEFAULT_ORBIT_MAX_CYCLES: u32 = 200;
/// The periodic solver's integrator, chosen by the convergence study (docs/MODEL.md,
/// `examples/orbit_convergence.rs`): Heun, whose order the valves' closing cuts to about
/// one, needs a step 8 times finer for the same error.
pub const PERIODIC_INTEGRATOR: Integrator = Integrator::Rk4;
/// The periodic solver's step, s (0.43 s in 1 720 steps): at 860 steps patients away from
/// the reference were up to 1.4% of range off the Δt → 0 limit and noise-free fits of
/// fine-step data 0.2–1.5% off on the key parameters; at 1 720 the tracings are within
/// 0.05% (a valve's closing 0.5% at worst) and the fits within 0.05–0.44% (docs/MODEL.md,
/// "Convergence study").
pub const PERIODIC_DT: f64 = 2.5e-4;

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
        scale_of(lo, hi)
    })
}

/// The chord step of the periodic search (docs/MODEL.md, "How it is found"): a Newton step
/// on the cycle map with the Jacobian frozen at the reference fetus's orbit, built once per
/// scheme (step, integrator, heart rate) and shared by every run of it.
///
/// The one-cycle map conserves the blood volume, cᵀG(x) = cᵀx, so its Jacobian M has
/// cᵀ(I − M) = 0 and I − M is singular (the orbits form a family, one per volume). With e the
/// vector that raises every compartment's pressure by 1, B = I − M + e·cᵀ is not: B·δ = r
/// gives cᵀδ = 0 and (I − M)·δ = r whenever cᵀr = 0, which a cycle's change r = G(x) − x
/// has. So δ = B⁻¹·r is the Newton step at the reference that keeps the volume; at another
/// parameter set it is a good step (M changes little) whose volume is made exact along e.
#[derive(Debug)]
pub(crate) struct Chord {
    /// B⁻¹, row-major, in the states' own units.
    inverse: [State; NUM_STATES],
    /// The reference fetus's orbit at the cycle's onset: the search's start, moved along e
    /// to each run's blood volume.
    start: State,
}

/// Which states rise when every compartment's pressure does (e above): the 19 pressures.
fn pressure_states() -> State {
    let mut e = [0.0; NUM_STATES];
    for &(s, _) in COMPARTMENTS.iter() {
        e[s] = 1.0;
    }
    e
}

/// The blood volume's weights c (Σ c_i·x_i is [`blood_volume`]).
fn volume_weights(params: &ParameterSet) -> State {
    let mut c = [0.0; NUM_STATES];
    for &(s, k) in COMPARTMENTS.iter() {
        c[s] = params.get(k);
    }
    for s in [tr::V_LV, tr::V_LA, tr::V_RV, tr::V_RA] {
        c[s] = 1.0;
    }
    c
}

/// The inverse of `a` by Gauss–Jordan elimination with partial pivoting (plain IEEE
/// arithmetic in a fixed order, so the same bits on every machine); `None` when singular.
fn invert(mut a: [State; NUM_STATES]) -> Option<[State; NUM_STATES]> {
    let mut inv = [[0.0; NUM_STATES]; NUM_STATES];
    for (i, row) in inv.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for col in 0..NUM_STATES {
        let mut pivot = col;
        for r in col + 1..NUM_STATES {
            if a[r][col].abs() > a[pivot][col].abs() {
                pivot = r;
            }
        }
        let size = a[pivot][col].abs();
        if size.is_nan() || size <= 1e-300 {
            return None;
        }
        a.swap(col, pivot);
        inv.swap(col, pivot);
        let d = a[col][col];
        for k in 0..NUM_STATES {
            a[col][k] /= d;
            inv[col][k] /= d;
        }
        for r in 0..NUM_STATES {
            if r == col {
                continue;
            }
            let f = a[r][col];
            if f == 0.0 {
                continue;
            }
            for k in 0..NUM_STATES {
                a[r][k] -= f * a[col][k];
                inv[r][k] -= f * inv[col][k];
            }
        }
    }
    Some(inv)
}

impl Chord {
    /// The start of a search for `params`: the reference orbit's state moved along e to
    /// the blood volume of the fixed initial state under `params` (the volume whose orbit
    /// is the answer).
    pub(crate) fn start_for(&self, params: &ParameterSet) -> State {
        let target = blood_volume(params, &initial_state());
        let mut x = self.start;
        let c = volume_weights(params);
        let e = pressure_states();
        let ce: f64 = (0..NUM_STATES).map(|i| c[i] * e[i]).sum();
        let shift = (target - blood_volume(params, &x)) / ce;
        for i in 0..NUM_STATES {
            x[i] += e[i] * shift;
        }
        x
    }

    /// The chord step from `x` whose cycle ended at `end`, its volume made that of `c`'s
    /// weights exactly: `x + δ`.
    fn step(&self, x: &State, end: &State, c: &State) -> State {
        let r: State = std::array::from_fn(|i| end[i] - x[i]);
        let mut d = [0.0; NUM_STATES];
        for i in 0..NUM_STATES {
            let mut v = 0.0;
            for k in 0..NUM_STATES {
                v += self.inverse[i][k] * r[k];
            }
            d[i] = v;
        }
        let e = pressure_states();
        let mut cd = 0.0;
        let mut ce = 0.0;
        for i in 0..NUM_STATES {
            cd += c[i] * d[i];
            ce += c[i] * e[i];
        }
        let fix = cd / ce;
        let mut out: State = std::array::from_fn(|i| x[i] + (d[i] - e[i] * fix));
        clamp_valves(&mut out);
        out
    }
}

/// Tolerance of the reference orbit a chord is built on.
const CHORD_TOLERANCE: f64 = 1e-10;
/// Step of the finite differences of the reference's cycle map, a fraction of each state's
/// range over the cycle.
const CHORD_STEP: f64 = 1e-6;

/// The chords built so far, by scheme: (dt, heart rate) bits and integrator.
type ChordKey = (u64, u64, u8);
static CHORDS: OnceLock<Mutex<HashMap<ChordKey, Option<Arc<Chord>>>>> = OnceLock::new();

impl Simulator {
    /// The chord of this simulator's scheme, built on first use and shared (`None` when the
    /// reference fetus has no orbit under it: the search is then plain Anderson from the
    /// fixed initial state).
    pub(crate) fn chord(&self) -> Option<Arc<Chord>> {
        let key = (
            self.config.dt.to_bits(),
            self.config.heart_rate.map_or(0, f64::to_bits),
            self.config.integrator as u8,
        );
        let cache = CHORDS.get_or_init(|| Mutex::new(HashMap::new()));
        let mut map = cache.lock().unwrap_or_else(|e| e.into_inner());
        map.entry(key)
            .or_insert_with(|| self.build_chord().map(Arc::new))
            .clone()
    }

    /// The reference fetus's orbit by plain Anderson, then its cycle map's Jacobian by
    /// forward differences and B⁻¹ (see [`Chord`]). About 50 cycles, once per scheme.
    fn build_chord(&self) -> Option<Chord> {
        let reference = ParameterSet::reference();
        let p = Periodic {
            tolerance: CHORD_TOLERANCE,
            max_cycles: DEFAULT_ORBIT_MAX_CYCLES,
        };
        let orbit = self
            .run_periodic_with(&reference, &p, &initial_state(), None)
            .ok()?;
        let n = orbit.samples;
        let states: Vec<f64> = (0..NUM_STATES)
            .flat_map(|i| orbit.series(i).iter().copied())
            .collect();
        let w = state_scales(&states, n);
        let x: State = std::array::from_fn(|i| orbit.series(i)[0]);
        let model = Model::new(&reference, self.config.dt);
        let cycle = |mut y: State| -> Option<State> {
            let mut sink = NoSink;
            let r = with_stepper!(self, &model, |step| self.cycles_alone(
                &mut y,
                &mut sink,
                step,
                0..1,
                1
            ));
            r.ok().map(|_| y)
        };
        let g0 = cycle(x)?;
        let c = volume_weights(&reference);
        let e = pressure_states();
        // B = I − M + e·cᵀ, column by column.
        let mut b = [[0.0; NUM_STATES]; NUM_STATES];
        for j in 0..NUM_STATES {
            let h = CHORD_STEP * w[j];
            let mut y = x;
            y[j] += h;
            let g = cycle(y)?;
            for i in 0..NUM_STATES {
                let m = (g[i] - g0[i]) / h;
                b[i][j] = if i == j { 1.0 } else { 0.0 } - m + e[i] * c[j];
            }
        }
        // Inverted in units of each state's range, for the pivoting's sake.
        let bw: [State; NUM_STATES] =
            std::array::from_fn(|i| std::array::from_fn(|j| b[i][j] * w[j] / w[i]));
        let iw = invert(bw)?;
        let inverse = std::array::from_fn(|i| std::array::from_fn(|j| iw[i][j] * w[i] / w[j]));
        if !inverse.iter().flatten().all(|v: &f64| v.is_finite()) {
            return None;
        }
        Some(Chord { inverse, start: x })
    }
}

/// Each state's least and greatest sample over a cycle, for the stopping test, passing the
/// samples on to `inner` (which records them, or not: a cycle far from the orbit is not).
pub(super) struct RangeSink<R, S> {
    lo: [R; NUM_STATES],
    hi: [R; NUM_STATES],
    inner: S,
}

impl<R: Real, S> RangeSink<R, S> {
    pub(super) fn new(inner: S) -> Self {
        Self {
            lo: [R::splat(f64::INFINITY); NUM_STATES],
            hi: [R::splat(f64::NEG_INFINITY); NUM_STATES],
            inner,
        }
    }
}

impl<R: Real, S: Sink<R>> Sink<R> for RangeSink<R, S> {
    #[inline(always)]
    fn state(&mut self, s: usize, x: &[R; NUM_STATES]) {
        for i in 0..NUM_STATES {
            self.lo[i] = self.lo[i].smaller(x[i]);
            self.hi[i] = self.hi[i].larger(x[i]);
        }
        self.inner.state(s, x);
    }
    #[inline(always)]
    fn outputs(&mut self, s: usize, y: &[R; NUM_OUTPUTS]) {
        self.inner.outputs(s, y);
    }
}

/// The scale of a state whose samples over the cycle lie in [lo, hi]: its range, at least
/// 10⁻⁶ of its largest |value| and 10⁻¹² (a valve that never opens has no range).
fn scale_of(lo: f64, hi: f64) -> f64 {
    let big = hi.abs().max(lo.abs());
    (hi - lo).max(1e-6 * big).max(1e-12)
}

/// A cycle is recorded when the change it is predicted to leave is at most this many times
/// the tolerance (it may be the orbit). The prediction is the last cycle's change times the
/// square of its ratio to the one before (the search converges faster than linearly; after
/// one cycle, the last change itself). A cycle that converges unrecorded is integrated once
/// more, recorded: the same bits, from the same state. A recorded cycle costs about twice an
/// unrecorded one.
const RECORD_BELOW: f64 = 10.0;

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
    /// The chord and this run's volume weights; `None`: plain Anderson on the cycle map.
    chord: Option<(Arc<Chord>, State)>,
    /// Whether `x` is not a state the integrator reached (an extrapolation, or the chord's
    /// start).
    extrapolated: bool,
    /// The last state the integrator reached, if any cycle has ended.
    last_end: Option<State>,
    /// The largest change of a state over the last cycle and over the one before, relative
    /// to its scale (∞ before there was one).
    last_change: f64,
    change_before: f64,
    /// The last cycle was the orbit but was not recorded: the next one repeats it.
    replay: bool,
}

impl OrbitSearch {
    /// A search from `x0`, with the chord step when `chord` is given (`params`' volume
    /// weights), and `x0` a state the integrator reached or not.
    pub(crate) fn new(
        x0: State,
        chord: Option<&Arc<Chord>>,
        params: &ParameterSet,
        extrapolated: bool,
    ) -> Self {
        Self {
            x: x0,
            cycles: 0,
            anderson: Anderson::default(),
            chord: chord.map(|c| (Arc::clone(c), volume_weights(params))),
            extrapolated,
            last_end: None,
            last_change: f64::INFINITY,
            change_before: f64::INFINITY,
            replay: false,
        }
    }

    /// The search of `params` from the chord's start when there is a chord, else from the
    /// fixed initial state.
    pub(crate) fn standard(chord: Option<&Arc<Chord>>, params: &ParameterSet) -> Self {
        match chord {
            Some(c) => Self::new(c.start_for(params), Some(c), params, true),
            None => Self::new(initial_state(), None, params, false),
        }
    }

    /// Whether the next cycle is to be recorded.
    pub(crate) fn records_next(&self, p: &Periodic) -> bool {
        let (last, before) = (self.last_change, self.change_before);
        let predicted = if before.is_finite() {
            let ratio = (last / before).min(1.0);
            last * ratio * ratio
        } else {
            last
        };
        self.replay || predicted <= RECORD_BELOW * p.tolerance
    }

    /// After a cycle from `self.x` ending at `end`, each of whose states' samples lay in
    /// [lo, hi]; `recorded` when its samples were.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn tell(
        &mut self,
        end: &State,
        lo: &State,
        hi: &State,
        recorded: bool,
        samples: usize,
        p: &Periodic,
        dt: f64,
    ) -> Progress {
        self.cycles += 1;
        self.last_end = Some(*end);
        let scale: State = std::array::from_fn(|i| scale_of(lo[i], hi[i]));
        let mut worst = (0, 0.0);
        for i in 0..NUM_STATES {
            let e = (end[i] - self.x[i]).abs() / scale[i];
            // NaN never passes: the cycle ended in bounds, so it cannot be NaN.
            if e > worst.1 {
                worst = (i, e);
            }
        }
        self.change_before = self.last_change;
        self.last_change = worst.1;
        if worst.1 <= p.tolerance {
            if recorded {
                return Progress::Converged;
            }
            self.replay = true;
            return Progress::Next;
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
        let image = match &self.chord {
            Some((chord, c)) => chord.step(&self.x, end, c),
            None => *end,
        };
        let next = self.anderson.next(&self.x, &image, &w);
        self.extrapolated = next != *end;
        self.x = next;
        Progress::Next
    }

    /// After a cycle from `self.x` that left the bounds: `true` when the search goes on
    /// (the start was not a state the integrator reached: it goes back to the last one
    /// that was, or to the fixed initial state, as plain Anderson), `false` when the run
    /// itself diverged.
    pub(crate) fn retreat(&mut self) -> bool {
        if !self.extrapolated {
            return false;
        }
        self.cycles += 1;
        self.anderson.reset();
        self.chord = None;
        self.x = self.last_end.unwrap_or_else(initial_state);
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
        x0: Option<&State>,
    ) -> Result<Tracings, Diverged> {
        let chord = self.chord();
        let search = match x0 {
            Some(x0) => OrbitSearch::new(*x0, chord.as_ref(), params, false),
            None => OrbitSearch::standard(chord.as_ref(), params),
        };
        self.run_search(params, p, search)
    }

    /// [`Self::run_periodic`] from `x0` with the chord `chord` or plain Anderson.
    fn run_periodic_with(
        &self,
        params: &ParameterSet,
        p: &Periodic,
        x0: &State,
        chord: Option<&Arc<Chord>>,
    ) -> Result<Tracings, Diverged> {
        self.run_search(params, p, OrbitSearch::new(*x0, chord, params, false))
    }

    /// The search `search` to its end.
    fn run_search(
        &self,
        params: &ParameterSet,
        p: &Periodic,
        mut search: OrbitSearch,
    ) -> Result<Tracings, Diverged> {
        let model = Model::new(params, self.config.dt);
        let n = self.act.steps_per_cycle();
        let mut data = vec![0.0; n * NUM_TRACINGS];
        loop {
            let c = search.cycles as usize;
            if c >= p.max_cycles as usize && !search.replay {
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
            let record = search.records_next(p);
            let (result, lo, hi) = if record {
                self.lone_cycle(&model, &mut x, c, ScalarSink::new(&mut data, n))
            } else {
                self.lone_cycle(&model, &mut x, c, NoSink)
            };
            if let Err((saved, first_step, phases)) = result {
                if search.retreat() {
                    continue;
                }
                return Err(self.locate_divergence(params, saved, first_step, phases));
            }
            match search.tell(&x, &lo, &hi, record, n, p, self.config.dt) {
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

    /// Cycle `c` of a lone search from `x`, its samples into `inner`: the outcome and each
    /// state's least and greatest sample.
    #[allow(clippy::type_complexity)]
    fn lone_cycle<S: Sink<f64>>(
        &self,
        model: &Model<f64>,
        x: &mut State,
        c: usize,
        inner: S,
    ) -> (
        Result<(), (State, usize, std::ops::Range<usize>)>,
        State,
        State,
    ) {
        let mut sink = RangeSink::new(inner);
        let r = with_stepper!(self, model, |step| self.cycles_alone(
            x,
            &mut sink,
            step,
            c..c + 1,
            c
        ));
        (r, sink.lo, sink.hi)
    }

    /// One cycle of a batch's lanes from `x`, their samples into `inner` (a lane that leaves
    /// the bounds is retired, not stopped at): each state's least and greatest sample.
    #[inline(always)]
    fn lanes_cycle<W: LaneVec + Bounded, S: Sink<W>>(
        &self,
        model: &Model<W>,
        x: &mut [W; NUM_STATES],
        retired: &mut u32,
        inner: S,
    ) -> ([W; NUM_STATES], [W; NUM_STATES]) {
        let mut sink = RangeSink::new(inner);
        let result = with_stepper!(self, model, |step| self.integrate_cycles(
            x,
            &mut sink,
            step,
            retired,
            0..1,
            0
        ));
        debug_assert!(result.is_ok(), "a batch retires lanes instead of stopping");
        (sink.lo, sink.hi)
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
        let chord = self.chord();
        let mut out: Vec<Option<Result<Tracings, Diverged>>> = vec![None; params.len()];
        // Each lane's set (index into `params`) and search.
        let mut lanes: Vec<Option<(usize, OrbitSearch)>> = vec![None; width];
        let mut bufs: Vec<Vec<f64>> = (0..width).map(|_| vec![0.0; total]).collect();
        let mut queue = 0..params.len();
        loop {
            for lane in lanes.iter_mut() {
                if lane.is_none() {
                    *lane = queue
                        .next()
                        .map(|k| (k, OrbitSearch::standard(chord.as_ref(), &params[k])));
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
            let record = lanes
                .iter()
                .flatten()
                .any(|(_, search)| search.records_next(p));
            let (lo, hi) = if record {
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
                self.lanes_cycle(&model, &mut x, &mut retired, LaneSink::<W>::new(data, n))
            } else {
                self.lanes_cycle(&model, &mut x, &mut retired, NoSink)
            };
            let lanes_of = |v: &[W; NUM_STATES]| -> Vec<[f64; MAX_WIDTH]> {
                v.iter()
                    .map(|v| {
                        let mut a = [0.0; MAX_WIDTH];
                        v.store(&mut a);
                        a
                    })
                    .collect()
            };
            let finals = lanes_of(&x);
            let (los, his) = (lanes_of(&lo), lanes_of(&hi));
            for l in 0..width {
                let Some((k, search)) = lanes[l].as_mut() else {
                    continue;
                };
                let k = *k;
                if retired & (1 << l) != 0 {
                    out[k] = Some(self.run_periodic(&params[k], p, None));
                    lanes[l] = None;
                    continue;
                }
                let end: State = std::array::from_fn(|i| finals[i][l]);
                let lo: State = std::array::from_fn(|i| los[i][l]);
                let hi: State = std::array::from_fn(|i| his[i][l]);
                match search.tell(&end, &lo, &hi, record, n, p, self.config.dt) {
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
