//! The closed-loop lumped model of the fetal circulation (MODEL.md §2–4, the paper's
//! appendix D1–D29 and A1–A30) and its explicit integrators.
//!
//! The hot loop works on a fixed-size state array, with every parameter turned into the
//! reciprocal it multiplies by, and the two activation functions tabulated once per cycle
//! phase: a step does no allocation, no division by a parameter and no transcendental call
//! except the foramen-ovale power law and three square roots.

use crate::error::ConfigError;
use crate::model::dual::Dual;
use crate::model::lanes::{LANES, Lanes, Real};
use crate::model::params::{NUM_PARAMS, ParameterSet, p};
use crate::model::simd::Kernel;
use crate::model::tracings::{NUM_OUTPUTS, NUM_STATES, NUM_TRACINGS, TRACING_NAMES, Tracings, tr};
use crate::model::wide::LaneVec;
use std::mem::MaybeUninit;

mod tangent;

pub use orbit::{
    DEFAULT_ORBIT_MAX_CYCLES, DEFAULT_ORBIT_TOLERANCE, PERIODIC_DT, PERIODIC_INTEGRATOR,
};

/// Cardiac cycle, s.
pub const T_C: f64 = 0.43;
/// Ventricular systole, s.
pub const T_S: f64 = 0.22;
/// Atrial systole, s.
pub const T_SA: f64 = 0.13;
/// Atrial contraction starts this long before the ventricular one, s.
pub const TAU: f64 = 0.1;
/// Exponent of both activation functions.
pub const ALPHA: f64 = 0.3;
/// The paper's integration step, s.
pub const DEFAULT_DT: f64 = 4e-4;
/// Cycles simulated before the recorded one is taken to be periodic.
pub const DEFAULT_CYCLES: u32 = 20;

/// A differential state vector (D1–D29 order).
pub type State = [f64; NUM_STATES];
/// The algebraic outputs (A1–A30 order).
pub type Outputs = [f64; NUM_OUTPUTS];

/// Ventricular activation A(t) (MODEL.md §2) at the reference timing; `t = 0` is the onset
/// of ventricular systole.
pub fn ventricular_activation(t: f64) -> f64 {
    Timing::REFERENCE.ventricular(t)
}

/// Atrial activation A_a(t) at the reference timing: the same shape over `T_SA`, starting
/// `TAU` before systole.
pub fn atrial_activation(t: f64) -> f64 {
    Timing::REFERENCE.atrial(t)
}

/// The cardiac timing of a run: the period and the activation durations (MODEL.md §2).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Timing {
    /// Cycle, s.
    pub t_c: f64,
    /// Ventricular systole, s.
    pub t_s: f64,
    /// Atrial systole, s.
    pub t_sa: f64,
    /// Atrial contraction starts this long before the ventricular one, s.
    pub tau: f64,
}

impl Timing {
    /// The paper's timing, 140 bpm.
    pub const REFERENCE: Self = Self {
        t_c: T_C,
        t_s: T_S,
        t_sa: T_SA,
        tau: TAU,
    };

    /// A cycle of `t_c` seconds: t_s, t_sa and τ scaled in proportion, t_c / [`T_C`]
    /// (docs/MODEL.md, "Heart rate").
    pub fn with_period(t_c: f64) -> Self {
        let f = t_c / T_C;
        Self {
            t_c,
            t_s: T_S * f,
            t_sa: T_SA * f,
            tau: TAU * f,
        }
    }

    /// Heart rate, beats per minute.
    pub fn bpm(&self) -> f64 {
        60.0 / self.t_c
    }

    /// Ventricular activation A(t).
    pub fn ventricular(&self, t: f64) -> f64 {
        let tp = t.rem_euclid(self.t_c);
        if tp < self.t_s {
            (0.5 * (1.0 - (2.0 * std::f64::consts::PI * tp / self.t_s).cos())).powf(ALPHA)
        } else {
            0.0
        }
    }

    /// Atrial activation A_a(t).
    pub fn atrial(&self, t: f64) -> f64 {
        let s = (t + self.tau).rem_euclid(self.t_c);
        if s < self.t_sa {
            (0.5 * (1.0 - (2.0 * std::f64::consts::PI * s / self.t_sa).cos())).powf(ALPHA)
        } else {
            0.0
        }
    }
}

/// The fixed initial state (MODEL.md §4), the same for every parameter set.
pub fn initial_state() -> State {
    let mut x = [0.0; NUM_STATES];
    let pressures = [
        (tr::p_AA, 44.4),
        (tr::p_AO1, 43.1),
        (tr::p_AO2, 41.4),
        (tr::p_AO3, 40.8),
        (tr::p_AO4, 40.3),
        (tr::p_PA1, 44.0),
        (tr::p_PA2, 43.1),
        (tr::p_LUNG, 11.0),
        (tr::p_CA, 42.1),
        (tr::p_BR, 32.4),
        (tr::p_SVC, 4.7),
        (tr::p_UB, 19.3),
        (tr::p_HE, 5.1),
        (tr::p_INTE, 11.1),
        (tr::p_VRE, 32.1),
        (tr::p_IVC, 4.3),
        (tr::p_PLAC, 22.4),
        (tr::p_UV, 6.7),
        (tr::p_LEG, 10.2),
    ];
    for (i, v) in pressures {
        x[i] = v;
    }
    x[tr::V_LV] = 8.0;
    x[tr::V_RV] = 8.0;
    x[tr::V_LA] = 3.0;
    x[tr::V_RA] = 3.0;
    x
}

/// The 19 vascular compartments: (pressure state, its compliance parameter).
pub const COMPARTMENTS: [(usize, usize); 19] = [
    (tr::p_AO1, p::C_AO1),
    (tr::p_AO2, p::C_AO2),
    (tr::p_AO3, p::C_AO3),
    (tr::p_AO4, p::C_AO4),
    (tr::p_PA2, p::C_PA2),
    (tr::p_LUNG, p::C_LUNG),
    (tr::p_BR, p::C_BR),
    (tr::p_SVC, p::C_SVC),
    (tr::p_UB, p::C_UB),
    (tr::p_IVC, p::C_IVC),
    (tr::p_HE, p::C_HE),
    (tr::p_INTE, p::C_INTE),
    (tr::p_VRE, p::C_VRE),
    (tr::p_PLAC, p::C_PLAC),
    (tr::p_LEG, p::C_LEG),
    (tr::p_UV, p::C_UV),
    (tr::p_CA, p::C_CA),
    (tr::p_AA, p::C_AA),
    (tr::p_PA1, p::C_PA1),
];

/// Total blood volume Σ C_i·p_i + V_LV + V_LA + V_RV + V_RA, ml (MODEL.md §4).
pub fn blood_volume(params: &ParameterSet, x: &State) -> f64 {
    let vascular: f64 = COMPARTMENTS
        .iter()
        .map(|&(s, c)| params.get(c) * x[s])
        .sum();
    vascular + x[tr::V_LV] + x[tr::V_LA] + x[tr::V_RV] + x[tr::V_RA]
}

/// Explicit integrator of a step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Integrator {
    /// Explicit Euler (the paper's forward model).
    #[default]
    Euler,
    /// Heun, the explicit trapezoidal rule (second order).
    Heun,
    /// The classical fourth-order Runge–Kutta scheme (the activations also at mid-step).
    Rk4,
}

impl Integrator {
    /// The name in job files and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::Euler => "euler",
            Self::Heun => "heun",
            Self::Rk4 => "rk4",
        }
    }

    /// Evaluations of the right-hand side per step.
    pub fn stages(self) -> usize {
        match self {
            Self::Euler => 1,
            Self::Heun => 2,
            Self::Rk4 => 4,
        }
    }
}

/// A job's solver when it names none: the periodic orbit (docs/MODEL.md, "Solvers"). The
/// run settings' own default, [`SimConfig::default`], stays the paper's scheme, so that run
/// settings stored or sent before the solver existed keep their meaning.
pub const DEFAULT_SOLVER: &str = "periodic";

/// What a run's answer is (docs/MODEL.md, "Solvers").
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Solver {
    /// The paper's numerical experiment: `cycles` cycles from the fixed initial state, the
    /// last one recorded.
    #[default]
    Paper,
    /// The periodic orbit of the ODE through the blood volume of the fixed initial state,
    /// found by Anderson-accelerated iteration of the one-cycle map.
    Periodic(Periodic),
}

impl Solver {
    /// The name in job files and on the command line.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Paper => "paper",
            Self::Periodic(_) => "periodic",
        }
    }

    pub fn is_paper(&self) -> bool {
        matches!(self, Self::Paper)
    }

    /// Whether a job file's `solver` is the default, [`DEFAULT_SOLVER`] (left out when
    /// serialised).
    pub fn is_default_name(name: &String) -> bool {
        name == DEFAULT_SOLVER
    }

    /// The periodic solver's settings, if this is it.
    pub fn periodic(&self) -> Option<&Periodic> {
        match self {
            Self::Paper => None,
            Self::Periodic(p) => Some(p),
        }
    }
}

/// Settings of the periodic solver.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Periodic {
    /// The orbit is found when one cycle changes no state by more than this fraction of the
    /// state's range over the cycle.
    pub tolerance: f64,
    /// Cycles integrated before the search gives up (a run that does not converge is
    /// reported as such, like a diverged one).
    pub max_cycles: u32,
}

impl Periodic {
    /// Whether these are the default settings (left out of a job when serialised).
    pub fn is_default(&self) -> bool {
        *self == Self::default()
    }

    /// Checks the settings, naming the job field at fault.
    pub fn check(&self) -> Result<(), (&'static str, String)> {
        if !(self.tolerance > 0.0 && self.tolerance < 1.0) {
            return Err((
                "periodic.tolerance",
                format!(
                    "the largest change of a state over the orbit's cycle, a fraction of its \
                     range in (0, 1), got {}",
                    self.tolerance
                ),
            ));
        }
        if self.max_cycles == 0 {
            return Err((
                "periodic.max_cycles",
                "the cap on the cycles of the search must be at least 1, got 0".into(),
            ));
        }
        Ok(())
    }
}

impl Default for Periodic {
    fn default() -> Self {
        Self {
            tolerance: DEFAULT_ORBIT_TOLERANCE,
            max_cycles: DEFAULT_ORBIT_MAX_CYCLES,
        }
    }
}

/// Which cycles a run records.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum Record {
    /// Only the last cycle (the "recorded cycle").
    #[default]
    LastCycle,
    /// Every cycle, from t = 0.
    AllCycles,
}

/// Settings of a forward run.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SimConfig {
    pub cycles: u32,
    /// Step, s. Without a heart rate it must divide the cycle `T_C` into a whole number of
    /// steps.
    pub dt: f64,
    pub integrator: Integrator,
    pub record: Record,
    /// Heart rate, bpm; `None`: the paper's 0.43 s cycle. The period 60/HR is rounded to a
    /// whole number of steps `dt` ([`Self::steps_per_cycle`]), and the activation timings
    /// scale with it ([`Timing::with_period`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub heart_rate: Option<f64>,
    /// The paper's scheme (the default; left out when serialised, so the farm's content
    /// hashes of paper runs are unchanged) or the periodic orbit. Under `periodic`, `cycles`
    /// is unused and `dt` and `integrator` are the orbit's scheme
    /// ([`SimConfig::periodic`] gives the one chosen by the convergence study).
    #[serde(default, skip_serializing_if = "Solver::is_paper")]
    pub solver: Solver,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            cycles: DEFAULT_CYCLES,
            dt: DEFAULT_DT,
            integrator: Integrator::Euler,
            record: Record::LastCycle,
            heart_rate: None,
            solver: Solver::Paper,
        }
    }
}

/// Heart rates a run accepts, bpm (the fetal range is about 110–160).
pub const HEART_RATE_RANGE: (f64, f64) = (60.0, 240.0);

impl SimConfig {
    /// Steps per cardiac cycle. Without a heart rate: `T_C/dt`, an error when `dt` does not
    /// divide the cycle. With one: 60/HR/dt rounded to the nearest whole number, so the
    /// model's period is within dt/2 of 60/HR.
    pub fn steps_per_cycle(&self) -> Result<usize, ConfigError> {
        if !(self.dt.is_finite() && self.dt > 0.0 && self.dt <= 0.01) {
            return Err(ConfigError::Dt(self.dt));
        }
        if let Some(hr) = self.heart_rate {
            let (lo, hi) = HEART_RATE_RANGE;
            if !(hr.is_finite() && (lo..=hi).contains(&hr)) {
                return Err(ConfigError::HeartRate(hr));
            }
            return Ok((60.0 / hr / self.dt).round() as usize);
        }
        let n = T_C / self.dt;
        let r = n.round();
        if (n - r).abs() > 1e-6 * n {
            return Err(ConfigError::DtNotDividingCycle(self.dt));
        }
        Ok(r as usize)
    }

    /// The cardiac timing of a run: the reference without a heart rate, else the period of
    /// whole steps nearest 60/HR with the activation timings scaled to it.
    pub fn timing(&self) -> Result<Timing, ConfigError> {
        let n = self.steps_per_cycle()?;
        Ok(match self.heart_rate {
            None => Timing::REFERENCE,
            Some(_) => Timing::with_period(n as f64 * self.dt),
        })
    }

    /// The periodic solver at `settings` with the scheme the convergence study chose
    /// ([`PERIODIC_INTEGRATOR`] at [`PERIODIC_DT`], docs/MODEL.md "Solvers").
    pub fn periodic(settings: Periodic) -> Self {
        Self {
            dt: PERIODIC_DT,
            integrator: PERIODIC_INTEGRATOR,
            solver: Solver::Periodic(settings),
            ..Self::default()
        }
    }

    /// The settings of a job's `solver` (`paper` or `periodic`, else an error naming the
    /// field): the paper's scheme at step `dt`, or the periodic solver at `periodic` with its
    /// own scheme, `dt` its step unless it is the paper's default.
    pub fn for_solver(
        solver: &str,
        periodic: Periodic,
        dt: f64,
    ) -> Result<Self, (&'static str, String)> {
        match solver {
            "paper" => Ok(Self {
                dt,
                ..Self::default()
            }),
            "periodic" => {
                periodic.check()?;
                let mut c = Self::periodic(periodic);
                if dt != DEFAULT_DT {
                    c.dt = dt;
                }
                Ok(c)
            }
            other => Err((
                "solver",
                format!("unknown solver `{other}` (expected paper or periodic)"),
            )),
        }
    }

    /// Checks the settings.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.cycles == 0 {
            return Err(ConfigError::Cycles(self.cycles));
        }
        if let Solver::Periodic(p) = self.solver {
            if !(p.tolerance > 0.0 && p.tolerance < 1.0) {
                return Err(ConfigError::OrbitTolerance(p.tolerance));
            }
            if p.max_cycles == 0 {
                return Err(ConfigError::OrbitMaxCycles(p.max_cycles));
            }
            if self.record == Record::AllCycles {
                return Err(ConfigError::OrbitAllCycles);
            }
        }
        self.steps_per_cycle().map(|_| ())
    }
}

/// A run that blew up, or a periodic solve that found no orbit: the typed outcome that
/// replaces NaN tracings (and never passes for a result).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Diverged {
    /// Index of the step whose result was out of bounds (0-based); for no orbit, the steps
    /// integrated.
    pub step: usize,
    /// Time at the end of that step, s.
    pub time: f64,
    /// The first state found out of bounds; for no orbit, the state that still changed most
    /// over the last cycle, relative to its range.
    pub variable: &'static str,
    /// Its value; for no orbit, that change over the state's range.
    pub value: f64,
    /// `Some` when the periodic solver found no orbit (no bound was crossed).
    pub no_orbit: Option<NoOrbit>,
}

/// A periodic solve that did not converge.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NoOrbit {
    /// Cycles integrated.
    pub cycles: u32,
    /// The tolerance asked for.
    pub tolerance: f64,
}

impl std::fmt::Display for Diverged {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.no_orbit {
            None => write!(
                f,
                "the model diverged at step {} (t = {:.4} s): {} = {}",
                self.step, self.time, self.variable, self.value
            ),
            Some(o) => write!(
                f,
                "the model found no periodic orbit in {} cycles ({} steps): {} still changed \
                 by {:.3e} of its range over the last cycle (tolerance {:e})",
                o.cycles, self.step, self.variable, self.value, o.tolerance
            ),
        }
    }
}

impl std::error::Error for Diverged {}

/// Sanity bounds of |state|: pressures (mmHg), flows (ml/s), volumes (ml). Beyond them a
/// run is diverged: no fetal circulation reaches them.
const BOUNDS: State = {
    let mut b = [1e4; NUM_STATES]; // pressures, mmHg
    let flows = [
        tr::Q_AA,
        tr::Q_AO12,
        tr::Q_APOL,
        tr::Q_ADUC,
        tr::Q_MITR,
        tr::Q_TRIC,
    ];
    let mut i = 0;
    while i < flows.len() {
        b[flows[i]] = 1e6;
        i += 1;
    }
    b[tr::V_LV] = 1e4;
    b[tr::V_LA] = 1e4;
    b[tr::V_RV] = 1e4;
    b[tr::V_RA] = 1e4;
    b
};

/// A ventricle's coefficients (A25–A26 or A28–A29).
#[derive(Debug, Clone, Copy)]
struct Ventricle<R> {
    u0: R,
    e_dia: R,
    e_sys: R,
    rv: R,
    rv2: R,
    k: R,
}

impl<R: Real> Ventricle<R> {
    /// From a getter of parameter `i` and the indices of the ventricle's U_0, E_dia, E_sys,
    /// R_v and K.
    #[inline(always)]
    fn build(v: &impl Fn(usize) -> R, [u0, e_dia, e_sys, rv, k]: [usize; 5]) -> Self {
        Self {
            u0: v(u0),
            e_dia: v(e_dia),
            e_sys: v(e_sys),
            rv: v(rv),
            rv2: v(rv) * v(rv),
            k: v(k),
        }
    }

    /// Outflow and pressure: K·Q² + 2·R_v·Q = P* − p_art solved exactly (MODEL.md §3),
    /// Q = 0 when P* ≤ p_art. Written without a branch: with d clamped at 0 the root is
    /// exactly 0 and p_V exactly P*.
    #[inline(always)]
    fn outflow(&self, a: R, v: R, p_art: R) -> (R, R) {
        let p_star = self.u0 * a + (self.e_dia + self.e_sys * a) * v;
        let d = (p_star - p_art).max0();
        // Cancellation-free root of K·Q² + 2·R_v·Q − d = 0.
        let q = d / (self.rv + (self.rv2 + self.k * d).sqrt());
        (q, p_star - self.rv * q)
    }
}

/// The model for one parameter set and step `dt`: parameters turned into what the
/// equations multiply by, with `dt` folded into the derivative coefficients so that
/// [`Model::increment`] gives `dt·f(x)` at the cost of `f(x)`.
#[derive(Debug, Clone)]
pub struct Model<R = f64> {
    dt: R,
    // 1/C of the 19 vascular compartments.
    ic_aa: R,
    ic_ao1: R,
    ic_ao2: R,
    ic_ao3: R,
    ic_ao4: R,
    ic_pa1: R,
    ic_pa2: R,
    ic_lung: R,
    ic_ca: R,
    ic_br: R,
    ic_ub: R,
    ic_svc: R,
    ic_ivc: R,
    ic_he: R,
    ic_inte: R,
    ic_vre: R,
    ic_plac: R,
    ic_leg: R,
    ic_uv: R,
    // 1/L.
    il_aa: R,
    il_caro: R,
    il_pa: R,
    il_da: R,
    il_li: R,
    il_ri: R,
    // Resistances that multiply a flow.
    r_aa: R,
    r_caro: R,
    r_pa: R,
    r_da: R,
    // 1/R of the algebraic links.
    g_isthm: R,
    g_dtao: R,
    g_daao: R,
    g_lung: R,
    g_la: R,
    g_mca: R,
    g_br: R,
    g_svc: R,
    g_uba: R,
    g_ubv: R,
    g_hv: R,
    g_ivc: R,
    g_ha: R,
    g_elg: R,
    g_mea: R,
    g_porv: R,
    g_rea: R,
    g_rev: R,
    g_ua: R,
    g_plac: R,
    g_fa: R,
    g_fv: R,
    // Ductus venosus A23: R_DV, R_DV², 4·K_DV.
    r_dv: R,
    r_dv2: R,
    k4_dv: R,
    k_da: R,
    k_li: R,
    k_ri: R,
    // Foramen ovale A24: 1/K_FO and 1/β.
    ik_fo: R,
    ibeta_fo: R,
    left: Ventricle<R>,
    right: Ventricle<R>,
    u_alo: R,
    ic_al: R,
    u_aro: R,
    ic_ar: R,
}

impl Model<f64> {
    pub fn new(params: &ParameterSet, dt: f64) -> Self {
        Self::build(|i| params.get(i), dt)
    }
}

impl Model<Lanes> {
    /// One parameter set per lane.
    pub fn new_lanes(params: &[ParameterSet; LANES], dt: f64) -> Self {
        Self::build(
            |i| Lanes::from_array(std::array::from_fn(|l| params[l].get(i))),
            dt,
        )
    }
}

impl<const K: usize> Model<Dual<K>> {
    /// Parameter `seeds[s].0` carries tangent `seeds[s].1` in slot `s` (at most `K` seeds);
    /// every other parameter is a constant.
    pub fn new_dual(params: &ParameterSet, seeds: &[(usize, f64)], dt: f64) -> Self {
        let slots: Vec<(usize, usize, f64)> = seeds
            .iter()
            .enumerate()
            .map(|(s, &(i, d))| (i, s, d))
            .collect();
        Self::new_dual_slots(params, &slots, dt)
    }

    /// Parameter `seeds[k].0` carries tangent `seeds[k].2` in slot `seeds[k].1` (slots
    /// below `K`); every other parameter is a constant.
    pub fn new_dual_slots(params: &ParameterSet, seeds: &[(usize, usize, f64)], dt: f64) -> Self {
        assert!(
            seeds.iter().all(|&(_, s, _)| s < K),
            "at most {K} tangents per pass"
        );
        Self::build(
            |i| match seeds.iter().find(|&&(j, _, _)| j == i) {
                Some(&(_, s, d)) => Dual::seeded(params.get(i), s, d),
                None => Dual::constant(params.get(i)),
            },
            dt,
        )
    }
}

impl<R: Real> Model<R> {
    /// Builds from a getter of parameter `i` (MODEL.md order).
    #[inline(always)]
    fn build(get: impl Fn(usize) -> R, dt: f64) -> Self {
        let v = |i: usize| get(i);
        let inv = |i: usize| R::splat(1.0) / get(i);
        // Derivative coefficients carry the step.
        let inv_dt = |i: usize| R::splat(dt) / get(i);
        Self {
            dt: R::splat(dt),
            ic_aa: inv_dt(p::C_AA),
            ic_ao1: inv_dt(p::C_AO1),
            ic_ao2: inv_dt(p::C_AO2),
            ic_ao3: inv_dt(p::C_AO3),
            ic_ao4: inv_dt(p::C_AO4),
            ic_pa1: inv_dt(p::C_PA1),
            ic_pa2: inv_dt(p::C_PA2),
            ic_lung: inv_dt(p::C_LUNG),
            ic_ca: inv_dt(p::C_CA),
            ic_br: inv_dt(p::C_BR),
            ic_ub: inv_dt(p::C_UB),
            ic_svc: inv_dt(p::C_SVC),
            ic_ivc: inv_dt(p::C_IVC),
            ic_he: inv_dt(p::C_HE),
            ic_inte: inv_dt(p::C_INTE),
            ic_vre: inv_dt(p::C_VRE),
            ic_plac: inv_dt(p::C_PLAC),
            ic_leg: inv_dt(p::C_LEG),
            ic_uv: inv_dt(p::C_UV),
            il_aa: inv_dt(p::L_AA),
            il_caro: inv_dt(p::L_CARO),
            il_pa: inv_dt(p::L_PA),
            il_da: inv_dt(p::L_DA),
            il_li: inv_dt(p::L_Li),
            il_ri: inv_dt(p::L_Ri),
            r_aa: v(p::R_AA),
            r_caro: v(p::R_CARO),
            r_pa: v(p::R_PA),
            r_da: v(p::R_DA),
            g_isthm: inv(p::R_ISTHM),
            g_dtao: inv(p::R_DTAO),
            g_daao: inv(p::R_DAAO),
            g_lung: inv(p::R_LUNG),
            g_la: inv(p::R_LA),
            g_mca: inv(p::R_MCA),
            g_br: inv(p::R_BR),
            g_svc: inv(p::R_SVC),
            g_uba: inv(p::R_UBA),
            g_ubv: inv(p::R_UBV),
            g_hv: inv(p::R_HV),
            g_ivc: inv(p::R_IVC),
            g_ha: inv(p::R_HA),
            g_elg: inv(p::R_ELG),
            g_mea: inv(p::R_MEA),
            g_porv: inv(p::R_PORV),
            g_rea: inv(p::R_REA),
            g_rev: inv(p::R_REV),
            g_ua: inv(p::R_UA),
            g_plac: inv(p::R_PLAC),
            g_fa: inv(p::R_FA),
            g_fv: inv(p::R_FV),
            r_dv: v(p::R_DV),
            r_dv2: v(p::R_DV) * v(p::R_DV),
            k4_dv: R::splat(4.0) * v(p::K_DV),
            k_da: v(p::K_DA),
            k_li: v(p::K_Li),
            k_ri: v(p::K_Ri),
            ik_fo: inv(p::K_FO),
            ibeta_fo: inv(p::beta_FO),
            left: Ventricle::build(&v, [p::U_LO, p::E_diaL, p::E_sysL, p::R_vL, p::K_LO]),
            right: Ventricle::build(&v, [p::U_RO, p::E_diaR, p::E_sysR, p::R_vR, p::K_RO]),
            u_alo: v(p::U_aLO),
            ic_al: inv(p::C_aL),
            u_aro: v(p::U_aRO),
            ic_ar: inv(p::C_aR),
        }
    }

    /// The algebraic outputs A1–A30 at state `x` (writes `y`) and the increments
    /// `dt·f(x)` of D1–D29 (writes `dx`), with ventricular activation `a` and atrial
    /// activation `aa`.
    ///
    /// One function on purpose, though long: split into the outputs and the derivatives
    /// (an array or a struct of values between them, the statements in their order or not),
    /// the exact Jacobian's dual passes ran 4–11% slower in `fetalfarm bench`, the plain
    /// runs alike. Its sections follow the paper's equations instead.
    #[inline(always)]
    pub fn increment(
        &self,
        x: &[R; NUM_STATES],
        a: R,
        aa: R,
        dx: &mut [R; NUM_STATES],
        y: &mut [R; NUM_OUTPUTS],
    ) {
        let p_ao1 = x[tr::p_AO1];
        let q_aa = x[tr::Q_AA];
        let p_ao2 = x[tr::p_AO2];
        let q_ao12 = x[tr::Q_AO12];
        let p_ao3 = x[tr::p_AO3];
        let p_ao4 = x[tr::p_AO4];
        let p_pa2 = x[tr::p_PA2];
        let q_apol = x[tr::Q_APOL];
        let p_lung = x[tr::p_LUNG];
        let q_aduc = x[tr::Q_ADUC];
        let p_br = x[tr::p_BR];
        let p_svc = x[tr::p_SVC];
        let p_ub = x[tr::p_UB];
        let p_ivc = x[tr::p_IVC];
        let p_he = x[tr::p_HE];
        let p_inte = x[tr::p_INTE];
        let p_vre = x[tr::p_VRE];
        let p_plac = x[tr::p_PLAC];
        let p_leg = x[tr::p_LEG];
        let p_uv = x[tr::p_UV];
        let p_ca = x[tr::p_CA];
        let p_aa = x[tr::p_AA];
        let p_pa1 = x[tr::p_PA1];
        let v_lv = x[tr::V_LV];
        let v_la = x[tr::V_LA];
        let q_mitr = x[tr::Q_MITR];
        let v_rv = x[tr::V_RV];
        let v_ra = x[tr::V_RA];
        let q_tric = x[tr::Q_TRIC];

        // Heart (A25–A30).
        let p_la = self.u_alo * aa + self.ic_al * v_la; // A27
        let p_ra = self.u_aro * aa + self.ic_ar * v_ra; // A30
        let (q_lv, p_lv) = self.left.outflow(a, v_lv, p_aa); // A25–A26
        let (q_rv, p_rv) = self.right.outflow(a, v_rv, p_pa1); // A28–A29

        // Vascular links (A1–A22).
        let q_arco = self.g_isthm * (p_ao1 - p_ao2); // A1
        let q_aodt = self.g_dtao * (p_ao2 - p_ao3); // A2
        let q_ao34 = self.g_daao * (p_ao3 - p_ao4); // A3
        let q_pa21 = self.g_lung * (p_pa2 - p_lung); // A4
        let q_lung = self.g_la * (p_lung - p_la); // A5
        let q_mca = self.g_mca * (p_ca - p_br); // A6
        let q_br = self.g_br * (p_br - p_svc); // A7
        let q_svc = self.g_svc * (p_svc - p_ra); // A8
        let q_ao13 = self.g_uba * (p_ao1 - p_ub); // A9
        let q_ub = self.g_ubv * (p_ub - p_svc); // A10
        let q_he = self.g_hv * (p_he - p_ivc); // A11
        let q_ivc = self.g_ivc * (p_ivc - p_ra); // A12
        let q_uv1 = self.g_ha * (p_uv - p_he); // A13
        let q_ao32 = self.g_elg * (p_ao3 - p_he); // A14
        let q_ao33 = self.g_mea * (p_ao3 - p_inte); // A15
        let q_inte = self.g_porv * (p_inte - p_he); // A16
        let q_kid = self.g_rea * (p_ao3 - p_vre); // A17
        let q_vre = self.g_rev * (p_vre - p_ivc); // A18
        let q_aom = self.g_ua * (p_ao4 - p_plac); // A19
        let q_plac = self.g_plac * (p_plac - p_uv); // A20
        let q_ao41 = self.g_fa * (p_ao4 - p_leg); // A21
        let q_leg = self.g_fv * (p_leg - p_ivc); // A22

        // A23: R_DV·Q + K_DV·Q·|Q| = d, cancellation-free for either sign of d.
        let d_dv = p_uv - p_ivc;
        let q_vduc =
            R::splat(2.0) * d_dv / (self.r_dv + (self.r_dv2 + self.k4_dv * d_dv.abs()).sqrt());
        // A24: one-way foramen ovale (0^(1/β) = 0 when closed).
        let q_fo = ((p_ivc - p_la).max0() * self.ik_fo).powf(self.ibeta_fo);

        *y = [
            q_arco, q_aodt, q_ao34, q_pa21, q_lung, q_mca, q_br, q_svc, q_ao13, q_ub, q_he, q_ivc,
            q_uv1, q_ao32, q_ao33, q_inte, q_kid, q_vre, q_aom, q_plac, q_ao41, q_leg, q_vduc,
            q_fo, p_lv, q_lv, p_la, p_rv, q_rv, p_ra,
        ];

        // One-way atrioventricular valves (D26, D29).
        let dq_mitr = R::closed_valve(
            q_mitr,
            p_la,
            p_lv,
            self.il_li * (p_la - p_lv - self.k_li * q_mitr * q_mitr.abs()),
        );
        let dq_tric = R::closed_valve(
            q_tric,
            p_ra,
            p_rv,
            self.il_ri * (p_ra - p_rv - self.k_ri * q_tric * q_tric.abs()),
        );

        *dx = [
            self.ic_ao1 * (q_aa - q_arco - q_ao12 - q_ao13), // D1
            self.il_aa * (p_aa - p_ao1 - self.r_aa * q_aa),  // D2
            self.ic_ao2 * (q_arco + q_aduc - q_aodt),        // D3
            self.il_caro * (p_ao1 - p_ca - self.r_caro * q_ao12), // D4
            // D5: the paper prints Q_VRE; the outflow to the kidney is Q_KID (A17), which is
            // what conserves volume with D17.
            self.ic_ao3 * (q_aodt - q_kid - q_ao32 - q_ao33 - q_ao34),
            self.ic_ao4 * (q_ao34 - q_ao41 - q_aom),  // D6
            self.ic_pa2 * (q_apol - q_pa21 - q_aduc), // D7
            self.il_pa * (p_pa1 - p_pa2 - self.r_pa * q_apol), // D8
            self.ic_lung * (q_pa21 - q_lung),         // D9
            self.il_da * (p_pa2 - p_ao2 - self.r_da * q_aduc - self.k_da * q_aduc * q_aduc.abs()), // D10
            self.ic_br * (q_mca - q_br),         // D11
            self.ic_svc * (q_br + q_ub - q_svc), // D12
            self.ic_ub * (q_ao13 - q_ub),        // D13
            self.ic_ivc * (q_he + q_vre + q_leg + q_vduc - q_ivc - q_fo), // D14
            self.ic_he * (q_uv1 + q_ao32 + q_inte - q_he), // D15
            self.ic_inte * (q_ao33 - q_inte),    // D16
            self.ic_vre * (q_kid - q_vre),       // D17
            self.ic_plac * (q_aom - q_plac),     // D18
            self.ic_leg * (q_ao41 - q_leg),      // D19
            self.ic_uv * (q_plac - q_uv1 - q_vduc), // D20
            self.ic_ca * (q_ao12 - q_mca),       // D21
            self.ic_aa * (q_lv - q_aa),          // D22
            self.ic_pa1 * (q_rv - q_apol),       // D23
            self.dt * (q_mitr - q_lv),           // D24
            self.dt * (q_lung + q_fo - q_mitr),  // D25
            dq_mitr,                             // D26
            self.dt * (q_tric - q_rv),           // D27
            self.dt * (q_svc + q_ivc - q_tric),  // D28
            dq_tric,                             // D29
        ];
    }

    /// The algebraic outputs at state `x` and activations `(a, aa)`.
    pub fn outputs(&self, x: &[R; NUM_STATES], a: R, aa: R) -> [R; NUM_OUTPUTS] {
        let mut dx = [R::splat(0.0); NUM_STATES];
        let mut y = [R::splat(0.0); NUM_OUTPUTS];
        self.increment(x, a, aa, &mut dx, &mut y);
        y
    }
}

/// Keeps the atrioventricular valve flows non-negative (MODEL.md §3).
#[inline(always)]
pub fn clamp_valves<R: Real>(x: &mut [R; NUM_STATES]) {
    x[tr::Q_MITR] = x[tr::Q_MITR].max0();
    x[tr::Q_TRIC] = x[tr::Q_TRIC].max0();
}

/// True when every state is finite and inside [`BOUNDS`].
#[inline(always)]
fn in_bounds(x: &State) -> bool {
    let mut ok = true;
    for i in 0..NUM_STATES {
        ok &= x[i].abs() <= BOUNDS[i];
    }
    ok
}

fn first_out_of_bounds(x: &State) -> (usize, f64) {
    (0..NUM_STATES)
        // NaN fails `<=` and so counts as out of bounds.
        .find(|&i| {
            !matches!(
                x[i].abs().partial_cmp(&BOUNDS[i]),
                Some(std::cmp::Ordering::Less | std::cmp::Ordering::Equal)
            )
        })
        .map(|i| (i, x[i]))
        .unwrap_or((0, x[0]))
}

/// One explicit Euler step: `x ← x + dt·f(x)`; `y` gets the outputs at the old state.
#[inline(always)]
pub fn euler_step<R: Real>(
    model: &Model<R>,
    x: &mut [R; NUM_STATES],
    act: (f64, f64),
    y: &mut [R; NUM_OUTPUTS],
) {
    let mut dx = [R::splat(0.0); NUM_STATES];
    model.increment(x, R::splat(act.0), R::splat(act.1), &mut dx, y);
    for i in 0..NUM_STATES {
        x[i] = x[i] + dx[i];
    }
    clamp_valves(x);
}

/// One Heun step (explicit trapezoidal): predictor `x̃ = x + dt·f(t, x)`, corrector
/// `x ← x + dt/2·(f(t, x) + f(t + dt, x̃))`; `act0`/`act1` are the activations at t and t + dt.
#[inline(always)]
pub fn heun_step<R: Real>(
    model: &Model<R>,
    x: &mut [R; NUM_STATES],
    act0: (f64, f64),
    act1: (f64, f64),
    y: &mut [R; NUM_OUTPUTS],
) {
    let zero = R::splat(0.0);
    let mut k1 = [zero; NUM_STATES];
    let mut k2 = [zero; NUM_STATES];
    let mut y2 = [zero; NUM_OUTPUTS];
    model.increment(x, R::splat(act0.0), R::splat(act0.1), &mut k1, y);
    let mut xp = *x;
    for i in 0..NUM_STATES {
        xp[i] = xp[i] + k1[i];
    }
    clamp_valves(&mut xp);
    model.increment(&xp, R::splat(act1.0), R::splat(act1.1), &mut k2, &mut y2);
    let half = R::splat(0.5);
    for i in 0..NUM_STATES {
        x[i] = x[i] + half * (k1[i] + k2[i]);
    }
    clamp_valves(x);
}

/// One classical Runge–Kutta step: `k1 = dt·f(t, x)`, `k2 = dt·f(t + dt/2, x + k1/2)`,
/// `k3 = dt·f(t + dt/2, x + k2/2)`, `k4 = dt·f(t + dt, x + k3)`,
/// `x ← x + (k1 + 2·k2 + 2·k3 + k4)/6`; every stage's state has its valve flows clamped, as
/// the step's result has. `act0`, `mid` and `act1` are the activations at t, t + dt/2 and
/// t + dt. Each stage's increment conserves the blood volume, so the step does.
#[inline(always)]
pub fn rk4_step<R: Real>(
    model: &Model<R>,
    x: &mut [R; NUM_STATES],
    act0: (f64, f64),
    mid: (f64, f64),
    act1: (f64, f64),
    y: &mut [R; NUM_OUTPUTS],
) {
    let zero = R::splat(0.0);
    let half = R::splat(0.5);
    let mut k1 = [zero; NUM_STATES];
    let mut k2 = [zero; NUM_STATES];
    let mut k3 = [zero; NUM_STATES];
    let mut k4 = [zero; NUM_STATES];
    let mut ys = [zero; NUM_OUTPUTS];
    model.increment(x, R::splat(act0.0), R::splat(act0.1), &mut k1, y);
    let mut xs = *x;
    for i in 0..NUM_STATES {
        xs[i] = x[i] + half * k1[i];
    }
    clamp_valves(&mut xs);
    model.increment(&xs, R::splat(mid.0), R::splat(mid.1), &mut k2, &mut ys);
    for i in 0..NUM_STATES {
        xs[i] = x[i] + half * k2[i];
    }
    clamp_valves(&mut xs);
    model.increment(&xs, R::splat(mid.0), R::splat(mid.1), &mut k3, &mut ys);
    for i in 0..NUM_STATES {
        xs[i] = x[i] + k3[i];
    }
    clamp_valves(&mut xs);
    model.increment(&xs, R::splat(act1.0), R::splat(act1.1), &mut k4, &mut ys);
    let sixth = R::splat(1.0 / 6.0);
    let two = R::splat(2.0);
    for i in 0..NUM_STATES {
        x[i] = x[i] + sixth * (k1[i] + two * (k2[i] + k3[i]) + k4[i]);
    }
    clamp_valves(x);
}

/// Activation values tabulated per step of one cycle (computed once per phase).
#[derive(Debug, Clone)]
pub struct ActivationTable {
    dt: f64,
    table: Vec<(f64, f64)>,
    /// At mid-step, `(j + 1/2)·dt` (only for [`Integrator::Rk4`], else empty).
    mid: Vec<(f64, f64)>,
}

impl ActivationTable {
    /// At the reference timing.
    pub fn new(dt: f64, steps_per_cycle: usize) -> Self {
        Self::with_timing(dt, steps_per_cycle, &Timing::REFERENCE)
    }

    /// At `timing` (whose period should be `steps_per_cycle·dt`).
    pub fn with_timing(dt: f64, steps_per_cycle: usize, timing: &Timing) -> Self {
        let table = (0..steps_per_cycle)
            .map(|j| {
                let t = j as f64 * dt;
                (timing.ventricular(t), timing.atrial(t))
            })
            .collect();
        Self {
            dt,
            table,
            mid: Vec::new(),
        }
    }

    /// With the mid-step activations too (for [`Integrator::Rk4`]).
    pub fn with_mid_steps(mut self, timing: &Timing) -> Self {
        let dt = self.dt;
        self.mid = (0..self.table.len())
            .map(|j| {
                let t = (j as f64 + 0.5) * dt;
                (timing.ventricular(t), timing.atrial(t))
            })
            .collect();
        self
    }

    /// (A, A_a) at step `k` (time `k·dt`).
    #[inline(always)]
    pub fn at(&self, k: usize) -> (f64, f64) {
        self.table[k % self.table.len()]
    }

    /// The table, one (A, A_a) per phase step of a cycle.
    pub fn phases(&self) -> &[(f64, f64)] {
        &self.table
    }

    pub fn steps_per_cycle(&self) -> usize {
        self.table.len()
    }

    pub fn dt(&self) -> f64 {
        self.dt
    }
}

/// Advances a state by one step from phase `j` of the cycle, writing the outputs at the
/// old state.
trait Stepper<R> {
    fn step(&self, x: &mut [R; NUM_STATES], j: usize, y: &mut [R; NUM_OUTPUTS]);
}

struct EulerStepper<'a, R> {
    model: &'a Model<R>,
    act: &'a [(f64, f64)],
}

impl<R: Real> Stepper<R> for EulerStepper<'_, R> {
    #[inline(always)]
    fn step(&self, x: &mut [R; NUM_STATES], j: usize, y: &mut [R; NUM_OUTPUTS]) {
        euler_step(self.model, x, self.act[j], y)
    }
}

struct HeunStepper<'a, R> {
    model: &'a Model<R>,
    act: &'a [(f64, f64)],
}

impl<R: Real> Stepper<R> for HeunStepper<'_, R> {
    #[inline(always)]
    fn step(&self, x: &mut [R; NUM_STATES], j: usize, y: &mut [R; NUM_OUTPUTS]) {
        let next = if j + 1 == self.act.len() { 0 } else { j + 1 };
        heun_step(self.model, x, self.act[j], self.act[next], y)
    }
}

struct Rk4Stepper<'a, R> {
    model: &'a Model<R>,
    act: &'a [(f64, f64)],
    mid: &'a [(f64, f64)],
}

impl<R: Real> Stepper<R> for Rk4Stepper<'_, R> {
    #[inline(always)]
    fn step(&self, x: &mut [R; NUM_STATES], j: usize, y: &mut [R; NUM_OUTPUTS]) {
        let next = if j + 1 == self.act.len() { 0 } else { j + 1 };
        rk4_step(self.model, x, self.act[j], self.mid[j], self.act[next], y)
    }
}

/// Runs `$body` with `$s` bound to a stepper of `$model` for `$sim`'s integrator.
macro_rules! with_stepper {
    ($sim:expr, $model:expr, |$s:ident| $body:expr) => {{
        let act = &$sim.act.table[..];
        match $sim.config.integrator {
            Integrator::Euler => {
                let $s = &EulerStepper { model: $model, act };
                $body
            }
            Integrator::Heun => {
                let $s = &HeunStepper { model: $model, act };
                $body
            }
            Integrator::Rk4 => {
                let $s = &Rk4Stepper {
                    model: $model,
                    act,
                    mid: &$sim.act.mid[..],
                };
                $body
            }
        }
    }};
}

// After `with_stepper!`, which it uses.
mod orbit;

/// Where a run's samples go: `write(lane, tracing, sample, value)`.
trait Sink<R> {
    fn state(&mut self, s: usize, x: &[R; NUM_STATES]);
    fn outputs(&mut self, s: usize, y: &[R; NUM_OUTPUTS]);
}

/// Samples staged per sink before they are written out. Written straight into the
/// tracing-major buffers, each step's 59 values (× lanes) would land on as many different
/// pages, a cycle's samples apart, and the page walks cost more than the step itself; staged,
/// each tracing's block is one contiguous write.
const BLOCK: usize = 32;

/// Samples of one run, tracing-major.
struct ScalarSink<'a> {
    data: &'a mut [f64],
    samples: usize,
    /// `stage[i][b]`: sample `start + b` of tracing `i`.
    stage: Box<[[f64; BLOCK]; NUM_TRACINGS]>,
    start: usize,
}

impl<'a> ScalarSink<'a> {
    fn new(data: &'a mut [f64], samples: usize) -> Self {
        Self {
            data,
            samples,
            stage: Box::new([[0.0; BLOCK]; NUM_TRACINGS]),
            start: 0,
        }
    }

    fn flush(&mut self, len: usize) {
        for (i, block) in self.stage.iter().enumerate() {
            let at = i * self.samples + self.start;
            self.data[at..at + len].copy_from_slice(&block[..len]);
        }
        self.start += len;
    }
}

impl Sink<f64> for ScalarSink<'_> {
    #[inline(always)]
    fn state(&mut self, s: usize, x: &State) {
        let b = s - self.start;
        for (i, &v) in x.iter().enumerate() {
            self.stage[i][b] = v;
        }
    }
    #[inline(always)]
    fn outputs(&mut self, s: usize, y: &Outputs) {
        let b = s - self.start;
        for (i, &v) in y.iter().enumerate() {
            self.stage[NUM_STATES + i][b] = v;
        }
        if b + 1 == BLOCK || s + 1 == self.samples {
            self.flush(b + 1);
        }
    }
}

/// Samples of a batch of runs, one tracing-major buffer per lane.
struct LaneSink<'a, W> {
    /// Each lane's tracings, written once each, never read: not zeroed ahead.
    data: Vec<&'a mut [MaybeUninit<f64>]>,
    samples: usize,
    /// `stage[i * BLOCK + b]`: sample `start + b` of tracing `i`, every lane.
    stage: Vec<W>,
    start: usize,
}

impl<'a, W: LaneVec> LaneSink<'a, W> {
    #[inline(always)]
    fn new(data: Vec<&'a mut [MaybeUninit<f64>]>, samples: usize) -> Self {
        Self {
            data,
            samples,
            stage: vec![W::splat(0.0); NUM_TRACINGS * BLOCK],
            start: 0,
        }
    }

    #[inline(always)]
    fn flush(&mut self, len: usize) {
        let mut lanes = [[0.0; MAX_WIDTH]; BLOCK];
        for (i, block) in self.stage.chunks_exact(BLOCK).enumerate() {
            for (v, out) in block[..len].iter().zip(lanes.iter_mut()) {
                v.store(out);
            }
            let at = i * self.samples + self.start;
            for (l, data) in self.data.iter_mut().enumerate() {
                for (d, v) in data[at..at + len].iter_mut().zip(&lanes) {
                    d.write(v[l]);
                }
            }
        }
        self.start += len;
    }
}

impl<W: LaneVec> Sink<W> for LaneSink<'_, W> {
    #[inline(always)]
    fn state(&mut self, s: usize, x: &[W; NUM_STATES]) {
        let b = s - self.start;
        for (i, &v) in x.iter().enumerate() {
            self.stage[i * BLOCK + b] = v;
        }
    }
    #[inline(always)]
    fn outputs(&mut self, s: usize, y: &[W; NUM_OUTPUTS]) {
        let b = s - self.start;
        for (i, &v) in y.iter().enumerate() {
            self.stage[(NUM_STATES + i) * BLOCK + b] = v;
        }
        if b + 1 == BLOCK || s + 1 == self.samples {
            self.flush(b + 1);
        }
    }
}

/// Tangents per dual pass where a run has no tangent-linear step ([`Simulator::run_tangents`]).
pub const CHUNK_DUAL: usize = 8;

/// The widest batch of any kernel.
const MAX_WIDTH: usize = 8;

/// The recorded cycle of some tracings of a dual pass: values and tangents.
#[derive(Debug, Clone)]
pub struct DualTrace<const K: usize> {
    /// The tracings recorded (indices into the 59).
    pub tracings: Vec<usize>,
    /// Samples per tracing (one cycle).
    pub samples: usize,
    /// `values[j][k]`: sample `k` of tracing `tracings[j]`, bit for bit the forward run's.
    pub values: Vec<Vec<f64>>,
    /// `tangents[j][k][s]`: its derivative along tangent slot `s`.
    pub tangents: Vec<Vec<[f64; K]>>,
}

impl<const K: usize> DualTrace<K> {
    /// `samples` zero samples of each of `tracings`.
    fn zeroed(tracings: &[usize], samples: usize) -> Self {
        Self {
            tracings: tracings.to_vec(),
            samples,
            values: vec![vec![0.0; samples]; tracings.len()],
            tangents: vec![vec![[0.0; K]; samples]; tracings.len()],
        }
    }
}

/// The (tracing, row) pairs of `tracings` that are states, and those that are outputs.
#[allow(clippy::type_complexity)]
fn split_tracings(tracings: &[usize]) -> (Vec<(usize, usize)>, Vec<(usize, usize)>) {
    let rows = tracings.iter().enumerate().map(|(row, &i)| (i, row));
    rows.partition(|&(i, _)| i < NUM_STATES)
}

/// What a tangent slot of a one-cycle dual pass ([`Simulator::last_cycle_dual`]) follows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Seed {
    /// Parameter `.0`, with tangent `.1` (its value, for the derivative in its logarithm).
    Param(usize, f64),
    /// Component `.0` of the state at the cycle's start, with tangent 1.
    State(usize),
}

/// A sink that records nothing.
struct NoSink;

impl<R> Sink<R> for NoSink {
    #[inline(always)]
    fn state(&mut self, _s: usize, _x: &[R; NUM_STATES]) {}
    #[inline(always)]
    fn outputs(&mut self, _s: usize, _y: &[R; NUM_OUTPUTS]) {}
}

/// Where a dual pass writes the tracings it records.
struct DualSink<'a, const K: usize> {
    /// (tracing, row of `trace`).
    states: Vec<(usize, usize)>,
    outputs: Vec<(usize, usize)>,
    trace: &'a mut DualTrace<K>,
}

impl<const K: usize> Sink<Dual<K>> for DualSink<'_, K> {
    #[inline(always)]
    fn state(&mut self, k: usize, x: &[Dual<K>; NUM_STATES]) {
        for &(i, row) in &self.states {
            self.trace.values[row][k] = x[i].v;
            self.trace.tangents[row][k] = x[i].t;
        }
    }
    #[inline(always)]
    fn outputs(&mut self, k: usize, y: &[Dual<K>; NUM_OUTPUTS]) {
        for &(i, row) in &self.outputs {
            self.trace.values[row][k] = y[i - NUM_STATES].v;
            self.trace.tangents[row][k] = y[i - NUM_STATES].t;
        }
    }
}

impl<const K: usize> Bounded for Dual<K> {
    #[inline(always)]
    fn check_chunk(x: &mut [Self; NUM_STATES], _retired: &mut u32) -> bool {
        let mut ok = true;
        for i in 0..NUM_STATES {
            ok &= x[i].v.abs() <= BOUNDS[i];
        }
        ok
    }
}

/// Runs the forward model for any number of parameter sets with one configuration; holds
/// the activation table so that a run allocates only its output.
#[derive(Debug, Clone)]
pub struct Simulator {
    config: SimConfig,
    act: ActivationTable,
    kernel: Kernel,
}

impl Simulator {
    pub fn new(config: SimConfig) -> Result<Self, ConfigError> {
        config.validate()?;
        let n = config.steps_per_cycle()?;
        let timing = config.timing()?;
        let mut act = ActivationTable::with_timing(config.dt, n, &timing);
        if config.integrator == Integrator::Rk4 {
            act = act.with_mid_steps(&timing);
        }
        Ok(Self {
            config,
            act,
            kernel: Kernel::best(),
        })
    }

    /// The same simulator on kernel `kernel` (results are bit-identical on every kernel);
    /// an error when this machine cannot run it.
    pub fn with_kernel(mut self, kernel: Kernel) -> Result<Self, ConfigError> {
        if !kernel.is_supported() {
            return Err(ConfigError::Kernel(kernel.name()));
        }
        self.kernel = kernel;
        Ok(self)
    }

    /// The kernel batches and dual passes run on.
    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    /// Runs stepped together in one batch on this simulator's kernel (a batch of this size,
    /// or a multiple, wastes no lane).
    pub fn batch_lanes(&self) -> usize {
        match self.kernel {
            Kernel::Avx512 | Kernel::Avx2 => 8,
            Kernel::Sse2 | Kernel::Portable => LANES,
        }
    }

    pub fn config(&self) -> &SimConfig {
        &self.config
    }

    pub fn activation(&self) -> &ActivationTable {
        &self.act
    }

    /// Total steps of a run.
    pub fn total_steps(&self) -> usize {
        self.config.cycles as usize * self.act.steps_per_cycle()
    }

    fn recorded_cycles(&self) -> usize {
        match self.config.record {
            Record::LastCycle => 1,
            Record::AllCycles => self.config.cycles as usize,
        }
    }

    /// One run from the fixed initial state.
    pub fn run(&self, params: &ParameterSet) -> Result<Tracings, Diverged> {
        if let Solver::Periodic(p) = &self.config.solver {
            return self.run_periodic(params, p, None);
        }
        self.run_from(params, &initial_state())
    }

    /// One run from a given state at t = 0: under the periodic solver, the orbit found from
    /// it.
    pub fn run_from(&self, params: &ParameterSet, x0: &State) -> Result<Tracings, Diverged> {
        if let Solver::Periodic(p) = &self.config.solver {
            return self.run_periodic(params, p, Some(x0));
        }
        let model = Model::new(params, self.config.dt);
        let n = self.act.steps_per_cycle();
        let first_cycle = self.config.cycles as usize - self.recorded_cycles();
        let samples = self.recorded_cycles() * n;
        let mut data = vec![0.0; samples * NUM_TRACINGS];
        let mut x = *x0;
        let mut sink = ScalarSink::new(&mut data, samples);
        let cycles = self.config.cycles as usize;
        let result = with_stepper!(self, &model, |step| self.cycles_alone(
            &mut x,
            &mut sink,
            step,
            0..cycles,
            first_cycle
        ));
        result.map_err(|(saved, first_step, phases)| {
            self.locate_divergence(params, saved, first_step, phases)
        })?;
        Ok(Tracings::new(
            self.config.dt,
            first_cycle * n,
            samples,
            n,
            data,
            x,
        ))
    }

    /// A forward run of `params` in dual numbers from the fixed initial state: parameter
    /// `seeds[s].0` carries tangent `seeds[s].1` in slot `s` (e.g. its value, for
    /// derivatives with respect to its logarithm). Records the last cycle of `tracings`
    /// with their exact derivatives (of the discrete scheme) along the seeds. A diverged run
    /// is reported as [`Self::run`] reports it.
    pub fn run_dual<const K: usize>(
        &self,
        params: &ParameterSet,
        seeds: &[(usize, f64)],
        tracings: &[usize],
    ) -> Result<DualTrace<K>, Diverged> {
        let seeds: Vec<Seed> = seeds.iter().map(|&(i, d)| Seed::Param(i, d)).collect();
        let cycles = self.config.cycles as usize;
        self.dual_cycles(params, &seeds, &initial_state(), 0..cycles, tracings)
            .map(|(trace, _)| trace)
    }

    /// The state at the start of the last cycle of a run from the fixed initial state, bit
    /// for bit the plain run's (nothing is recorded). A diverged run is reported as
    /// [`Self::run`] reports it, when it diverges before the last cycle.
    pub fn state_before_last_cycle(&self, params: &ParameterSet) -> Result<State, Diverged> {
        if self.config.solver.periodic().is_some() {
            let t = self.run(params)?;
            return Ok(std::array::from_fn(|i| t.series(i)[0]));
        }
        let model = Model::new(params, self.config.dt);
        let cycles = self.config.cycles as usize;
        let mut x = initial_state();
        let mut sink = NoSink;
        let result = with_stepper!(self, &model, |step| self.cycles_alone(
            &mut x,
            &mut sink,
            step,
            0..cycles - 1,
            cycles
        ));
        result.map_err(|(saved, first_step, phases)| {
            self.locate_divergence(params, saved, first_step, phases)
        })?;
        Ok(x)
    }

    /// The last cycle of a run in dual numbers, started from `x_s`, the state at its start
    /// ([`Self::state_before_last_cycle`]): seed `s` ([`Seed`]) carries tangent slot `s`,
    /// either a parameter's (the state `x_s` held fixed) or one of the start state's
    /// components (tangent 1). Records the cycle of `tracings` as [`Self::run_dual`] does
    /// (the values bit for bit the plain run's) and returns the state at the cycle's end with
    /// its tangents: the columns of the one-cycle map's Jacobian, ∂x_end/∂x_s and
    /// ∂x_end/∂p. A divergence names the step of the whole run.
    pub fn last_cycle_dual<const K: usize>(
        &self,
        params: &ParameterSet,
        seeds: &[Seed],
        x_s: &State,
        tracings: &[usize],
    ) -> Result<(DualTrace<K>, [Dual<K>; NUM_STATES]), Diverged> {
        let cycles = self.config.cycles as usize;
        self.dual_cycles(params, seeds, x_s, cycles - 1..cycles, tracings)
    }

    /// Dual cycles `cycles` from state `x0`, on this simulator's kernel.
    fn dual_cycles<const K: usize>(
        &self,
        params: &ParameterSet,
        seeds: &[Seed],
        x0: &State,
        cycles: std::ops::Range<usize>,
        tracings: &[usize],
    ) -> Result<(DualTrace<K>, [Dual<K>; NUM_STATES]), Diverged> {
        #[cfg(target_arch = "x86_64")]
        {
            if self.kernel == crate::model::simd::Kernel::Avx512 {
                // SAFETY: the AVX-512 kernel is active only where the CPU has AVX-512F.
                return unsafe { self.dual_avx512(params, seeds, x0, cycles, tracings) };
            }
            if self.kernel == crate::model::simd::Kernel::Avx2 {
                // SAFETY: the AVX2 kernel is active only where the CPU has AVX2.
                return unsafe { self.dual_avx2(params, seeds, x0, cycles, tracings) };
            }
        }
        self.dual_generic(params, seeds, x0, cycles, tracings)
    }

    // The per-instruction-set entry points (these two and `run_batch_avx512`/`_avx2`) are
    // written out rather than made by a macro: each is a one-line call that exists only to
    // compile the generic body with its `#[target_feature]`, the two pairs differ in shape
    // (a const generic here, a lane type there), and a macro taking generics and lane types
    // as tokens would be longer than the four functions and hide the `unsafe` items whose
    // safety the callers state.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512dq,avx512vl,avx2")]
    unsafe fn dual_avx512<const K: usize>(
        &self,
        params: &ParameterSet,
        seeds: &[Seed],
        x0: &State,
        cycles: std::ops::Range<usize>,
        tracings: &[usize],
    ) -> Result<(DualTrace<K>, [Dual<K>; NUM_STATES]), Diverged> {
        self.dual_generic(params, seeds, x0, cycles, tracings)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn dual_avx2<const K: usize>(
        &self,
        params: &ParameterSet,
        seeds: &[Seed],
        x0: &State,
        cycles: std::ops::Range<usize>,
        tracings: &[usize],
    ) -> Result<(DualTrace<K>, [Dual<K>; NUM_STATES]), Diverged> {
        self.dual_generic(params, seeds, x0, cycles, tracings)
    }

    #[inline(always)]
    fn dual_generic<const K: usize>(
        &self,
        params: &ParameterSet,
        seeds: &[Seed],
        x0: &State,
        cycles: std::ops::Range<usize>,
        tracings: &[usize],
    ) -> Result<(DualTrace<K>, [Dual<K>; NUM_STATES]), Diverged> {
        assert!(seeds.len() <= K, "at most {K} tangents per pass");
        let param_seeds: Vec<(usize, usize, f64)> = seeds
            .iter()
            .enumerate()
            .filter_map(|(s, seed)| match *seed {
                Seed::Param(i, d) => Some((i, s, d)),
                Seed::State(_) => None,
            })
            .collect();
        let model = Model::<Dual<K>>::new_dual_slots(params, &param_seeds, self.config.dt);
        let n = self.act.steps_per_cycle();
        let mut trace = DualTrace::zeroed(tracings, n);
        let (states, outputs) = split_tracings(tracings);
        let mut sink = DualSink {
            states,
            outputs,
            trace: &mut trace,
        };
        let mut x: [Dual<K>; NUM_STATES] = std::array::from_fn(|i| Dual::constant(x0[i]));
        for (s, seed) in seeds.iter().enumerate() {
            if let Seed::State(i) = *seed {
                x[i].t[s] = 1.0;
            }
        }
        let mut unused = 0;
        // Only the last cycle is recorded.
        let last = cycles.end - 1;
        let result = with_stepper!(self, &model, |step| self.integrate_cycles(
            &mut x,
            &mut sink,
            step,
            &mut unused,
            cycles,
            last
        ));
        result.map_err(|(saved, first_step, phases)| {
            let saved: State = std::array::from_fn(|i| saved[i].v);
            self.locate_divergence(params, saved, first_step, phases)
        })?;
        Ok((trace, x))
    }

    /// The exact derivatives of a whole run from the fixed initial state along `seeds`
    /// (parameter, its tangent; at most [`NUM_PARAMS`]), in one pass: the run is stepped
    /// once in `f64` and each step's linearisation is applied to the tangents, a vector of
    /// the kernel's width at a time (`tangent.rs`). Records the last cycle of `tracings` as
    /// [`Self::run_dual`] does, slot `s` following `seeds[s]`: the values bit for bit the
    /// plain run's, the tangents independent of the kernel and of the other seeds. Heun's
    /// scheme has no tangent-linear step here; it takes dual passes of [`CHUNK_DUAL`]
    /// tangents instead, with the same result.
    pub fn run_tangents(
        &self,
        params: &ParameterSet,
        seeds: &[(usize, f64)],
        tracings: &[usize],
    ) -> Result<DualTrace<NUM_PARAMS>, Diverged> {
        assert!(seeds.len() <= NUM_PARAMS, "at most {NUM_PARAMS} tangents");
        if self.config.integrator != Integrator::Euler {
            return self.tangents_by_dual_passes(params, seeds, tracings);
        }
        match self.kernel {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: a simulator holds a kernel only once `is_supported` has detected it.
            Kernel::Avx512 => unsafe { self.tangents_avx512(params, seeds, tracings) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as above.
            Kernel::Avx2 => unsafe { self.tangents_avx2(params, seeds, tracings) },
            _ => self.tangents_with::<Lanes>(params, seeds, tracings),
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512dq,avx512vl,avx2")]
    unsafe fn tangents_avx512(
        &self,
        params: &ParameterSet,
        seeds: &[(usize, f64)],
        tracings: &[usize],
    ) -> Result<DualTrace<NUM_PARAMS>, Diverged> {
        self.tangents_with::<crate::model::wide::Avx512x8>(params, seeds, tracings)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn tangents_avx2(
        &self,
        params: &ParameterSet,
        seeds: &[(usize, f64)],
        tracings: &[usize],
    ) -> Result<DualTrace<NUM_PARAMS>, Diverged> {
        self.tangents_with::<crate::model::wide::Avx2x8>(params, seeds, tracings)
    }

    /// [`Self::run_tangents`] by dual passes (any integrator).
    fn tangents_by_dual_passes(
        &self,
        params: &ParameterSet,
        seeds: &[(usize, f64)],
        tracings: &[usize],
    ) -> Result<DualTrace<NUM_PARAMS>, Diverged> {
        let n = self.act.steps_per_cycle();
        let mut out = DualTrace::zeroed(tracings, n);
        let passes: Vec<&[(usize, f64)]> = if seeds.is_empty() {
            vec![&[]]
        } else {
            seeds.chunks(CHUNK_DUAL).collect()
        };
        for (c, chunk) in passes.into_iter().enumerate() {
            let pass: DualTrace<CHUNK_DUAL> = self.run_dual(params, chunk, tracings)?;
            out.values = pass.values;
            let at = c * CHUNK_DUAL;
            for (row, samples) in pass.tangents.iter().enumerate() {
                for (k, t) in samples.iter().enumerate() {
                    out.tangents[row][k][at..at + chunk.len()].copy_from_slice(&t[..chunk.len()]);
                }
            }
        }
        Ok(out)
    }

    #[inline(always)]
    fn tangents_with<W: LaneVec>(
        &self,
        params: &ParameterSet,
        seeds: &[(usize, f64)],
        tracings: &[usize],
    ) -> Result<DualTrace<NUM_PARAMS>, Diverged> {
        let model = Model::new(params, self.config.dt);
        let w = W::WIDTH;
        // Each chunk's (parameter's kind, seed over its value), a lane each.
        let chunks: Vec<Vec<(tangent::ParamKind, f64)>> = seeds
            .chunks(w)
            .map(|c| {
                c.iter()
                    .map(|&(i, d)| (model.param_kind(i), d / params.get(i)))
                    .collect()
            })
            .collect();
        let parts = tangent::PassParts::new(&chunks, w);
        let per = NUM_STATES * w;
        // The state part takes [`GROUP`] vectors at a time, the last group fewer.
        const GROUP: usize = 3;
        let group = GROUP * per;
        // The state tangents, chunk-major, then state-major, `w` lanes per state.
        let mut tan = vec![0.0; chunks.len() * per];
        // The tangents after the step (the two swap places after each step).
        let mut next = vec![0.0; chunks.len() * per];
        let mut out = vec![0.0; NUM_OUTPUTS * w];
        let mut matrix = tangent::StepMatrix::new(&model);
        let n = self.act.steps_per_cycle();
        let cycles = self.config.cycles as usize;
        // The tangents' samples are appended as the recorded cycle reaches them, each
        // zeroed just before it is written (in cache), not all zeroed ahead.
        let mut trace = DualTrace {
            tracings: tracings.to_vec(),
            samples: n,
            values: vec![vec![0.0; n]; tracings.len()],
            tangents: (0..tracings.len()).map(|_| Vec::with_capacity(n)).collect(),
        };
        let (states, outputs) = split_tracings(tracings);
        // Outputs by their index in the 30.
        let outputs: Vec<(usize, usize)> = outputs
            .into_iter()
            .map(|(i, row)| (i - NUM_STATES, row))
            .collect();
        let act = &self.act.table[..];
        let mut x = initial_state();
        for c in 0..cycles {
            let record = c + 1 == cycles;
            let mut j0 = 0;
            while j0 < n {
                let j1 = (j0 + CHECK_EVERY).min(n);
                let saved = x;
                for (j, &(a, aa)) in act.iter().enumerate().take(j1).skip(j0) {
                    let mut dx = [0.0; NUM_STATES];
                    let mut y = [0.0; NUM_OUTPUTS];
                    model.increment(&x, a, aa, &mut dx, &mut y);
                    let mut x1 = x;
                    for i in 0..NUM_STATES {
                        x1[i] = x[i] + dx[i];
                    }
                    clamp_valves(&mut x1);
                    let lin = model.partials(&x, a, &y, &x1);
                    model.varying_rows(&lin, &mut matrix);
                    if record {
                        for samples in &mut trace.tangents {
                            debug_assert_eq!(samples.len(), j, "samples in order");
                            samples.push([0.0; NUM_PARAMS]);
                        }
                        for &(i, row) in &states {
                            trace.values[row][j] = x[i];
                        }
                        for &(i, row) in &outputs {
                            trace.values[row][j] = y[i];
                        }
                    }
                    let values = (&x, &dx, &y, a, aa);
                    if !record {
                        // The state parts of every chunk first, then the parameters' parts:
                        // a lane's scalar update right after its vector's store would wait
                        // for the store to complete.
                        for (t, t1) in tan.chunks(group).zip(next.chunks_mut(group)) {
                            match t.len() / per {
                                1 => Model::matrix_step::<W, 1>(&matrix, t, t1),
                                2 => Model::matrix_step::<W, 2>(&matrix, t, t1),
                                _ => Model::matrix_step::<W, GROUP>(&matrix, t, t1),
                            }
                        }
                        model.add_pass_parts(&parts, w, values, &lin, &mut next);
                        for t1 in next.chunks_mut(per) {
                            Model::clamp_tangents(&lin, t1, w);
                        }
                        std::mem::swap(&mut tan, &mut next);
                        x = x1;
                        continue;
                    }
                    let pairs = tan.chunks(per).zip(next.chunks_mut(per));
                    for (k, (chunk, (t, t1))) in chunks.iter().zip(pairs).enumerate() {
                        let at = k * w;
                        let used = chunk.len();
                        for &(i, row) in &states {
                            trace.tangents[row][j][at..at + used]
                                .copy_from_slice(&t[i * w..i * w + used]);
                        }
                        // The recorded cycle needs the outputs' tangents too.
                        model.tangent_step::<W>(&lin, t, t1, Some(&mut out));
                        for (l, &(p, scale)) in chunk.iter().enumerate() {
                            model.add_param_part_of(
                                p,
                                scale,
                                l,
                                w,
                                values,
                                &lin,
                                t1,
                                Some(&mut out),
                            );
                        }
                        Model::clamp_tangents(&lin, t1, w);
                        for &(i, row) in &outputs {
                            trace.tangents[row][j][at..at + used]
                                .copy_from_slice(&out[i * w..i * w + used]);
                        }
                    }
                    std::mem::swap(&mut tan, &mut next);
                    x = x1;
                }
                if !in_bounds(&x) {
                    return Err(self.locate_divergence(params, saved, c * n + j0, j0..j1));
                }
                j0 = j1;
            }
        }
        Ok(trace)
    }

    /// Runs many parameter sets from the fixed initial state, a batch at a time in SIMD
    /// lanes ([`Self::batch_lanes`] per batch on this simulator's kernel). Results are
    /// bit-identical to [`Self::run`] of each set, on every kernel.
    pub fn run_batch(&self, params: &[ParameterSet]) -> Vec<Result<Tracings, Diverged>> {
        match self.kernel {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: a simulator holds a kernel only once `is_supported` has detected it.
            Kernel::Avx512 => unsafe { self.run_batch_avx512(params) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as above.
            Kernel::Avx2 => unsafe { self.run_batch_avx2(params) },
            _ => self.run_batch_with::<Lanes>(params),
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512dq,avx512vl,avx2")]
    unsafe fn run_batch_avx512(&self, params: &[ParameterSet]) -> Vec<Result<Tracings, Diverged>> {
        self.run_batch_with::<crate::model::wide::Avx512x8>(params)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn run_batch_avx2(&self, params: &[ParameterSet]) -> Vec<Result<Tracings, Diverged>> {
        self.run_batch_with::<crate::model::wide::Avx2x8>(params)
    }

    #[inline(always)]
    fn run_batch_with<W: LaneVec + Bounded>(
        &self,
        params: &[ParameterSet],
    ) -> Vec<Result<Tracings, Diverged>> {
        if let Solver::Periodic(p) = &self.config.solver {
            if params.len() < 2 {
                return params.iter().map(|x| self.run(x)).collect();
            }
            return self.run_periodic_lanes::<W>(params, p);
        }
        let mut out = Vec::with_capacity(params.len());
        for chunk in params.chunks(W::WIDTH) {
            if chunk.len() < 2 {
                out.extend(chunk.iter().map(|p| self.run(p)));
                continue;
            }
            // Pad a short chunk with copies of its first set; the copies are dropped.
            let sets: Vec<ParameterSet> = (0..W::WIDTH)
                .map(|l| chunk.get(l).copied().unwrap_or(chunk[0]))
                .collect();
            let results = self.run_lanes::<W>(&sets);
            out.extend(results.into_iter().take(chunk.len()));
        }
        out
    }

    /// `W::WIDTH` runs stepped together. A lane that leaves the bounds is retired (the
    /// others go on undisturbed) and run again alone, which names its exact step; its result
    /// is the same as alone.
    #[inline(always)]
    fn run_lanes<W: LaneVec + Bounded>(
        &self,
        params: &[ParameterSet],
    ) -> Vec<Result<Tracings, Diverged>> {
        debug_assert_eq!(params.len(), W::WIDTH);
        let n = self.act.steps_per_cycle();
        let first_cycle = self.config.cycles as usize - self.recorded_cycles();
        let samples = self.recorded_cycles() * n;
        // Every sample of every tracing is written exactly once (by `LaneSink::flush`), so
        // the buffers are not zeroed first: that memset was about 6% of a batch's time.
        let total = samples * NUM_TRACINGS;
        let mut bufs: Vec<Vec<f64>> = (0..W::WIDTH).map(|_| Vec::with_capacity(total)).collect();
        let x0 = initial_state();
        let model = Model::<W>::build(|i| W::from_fn(|l| params[l].get(i)), self.config.dt);
        let mut x: [W; NUM_STATES] = std::array::from_fn(|i| W::splat(x0[i]));
        let mut retired = 0u32;
        let recorded = {
            let data = bufs
                .iter_mut()
                .map(|b| &mut b.spare_capacity_mut()[..total])
                .collect();
            let mut sink = LaneSink::<W>::new(data, samples);
            let result = with_stepper!(self, &model, |step| self.integrate(
                &mut x,
                &mut sink,
                step,
                &mut retired
            ));
            debug_assert!(result.is_ok(), "a batch retires lanes instead of stopping");
            sink.start
        };
        if recorded == samples {
            for b in &mut bufs {
                // SAFETY: the sink has flushed samples `0..samples` of each of the
                // `NUM_TRACINGS` tracings, i.e. written every one of the `total` entries.
                unsafe { b.set_len(total) };
            }
        } else {
            // Not reached (a batch retires lanes instead of stopping), but never hand out
            // unwritten samples: every lane is then run alone.
            retired = u32::MAX;
        }
        let finals: Vec<[f64; MAX_WIDTH]> = x
            .iter()
            .map(|v| {
                let mut a = [0.0; MAX_WIDTH];
                v.store(&mut a);
                a
            })
            .collect();
        (0..W::WIDTH)
            .map(|l| {
                if retired & (1 << l) != 0 {
                    self.run(&params[l])
                } else {
                    let xf: State = std::array::from_fn(|i| finals[i][l]);
                    Ok(Tracings::new(
                        self.config.dt,
                        first_cycle * n,
                        samples,
                        n,
                        std::mem::take(&mut bufs[l]),
                        xf,
                    ))
                }
            })
            .collect()
    }

    /// Steps `x` through every cycle. Each sample of a recorded cycle is the state before
    /// its step, with the outputs at that state. Bounds are checked every [`CHECK_EVERY`]
    /// steps; a chunk that ends out of bounds is reported as (state at its start, its first
    /// step, its phases) so that it can be stepped again to name the exact step.
    #[inline(always)]
    #[allow(clippy::type_complexity)]
    fn integrate<R: Real + Bounded, F: Stepper<R>, S: Sink<R>>(
        &self,
        x: &mut [R; NUM_STATES],
        sink: &mut S,
        step: &F,
        retired: &mut u32,
    ) -> Result<(), ([R; NUM_STATES], usize, std::ops::Range<usize>)> {
        let cycles = self.config.cycles as usize;
        self.integrate_cycles(
            x,
            sink,
            step,
            retired,
            0..cycles,
            cycles - self.recorded_cycles(),
        )
    }

    /// [`Self::integrate_cycles`] of one run, compiled once per stepper and sink: each
    /// integrator's loop in a function of its own. Inlined into [`Self::run_from`] beside
    /// RK4's (its loop inlined or only called), rustc 1.95 miscompiled the Euler loop: the
    /// paper's run lost blood volume (p_AA's mean 30.8 mmHg after 20 cycles instead of 44.3).
    /// Each loop on its own gives the paper's run bit for bit as before RK4 came.
    #[inline(never)]
    #[allow(clippy::type_complexity, clippy::result_large_err)]
    fn cycles_alone<F: Stepper<f64>, S: Sink<f64>>(
        &self,
        x: &mut State,
        sink: &mut S,
        step: &F,
        cycles: std::ops::Range<usize>,
        first_recorded_cycle: usize,
    ) -> Result<(), (State, usize, std::ops::Range<usize>)> {
        let mut unused = 0;
        self.integrate_cycles(x, sink, step, &mut unused, cycles, first_recorded_cycle)
    }

    /// [`Self::integrate`] over the cycles `cycles` only (`x` is the state at the start of
    /// the first), recording from cycle `first_recorded_cycle` on. Steps are numbered from
    /// the run's start, so a divergence names the step of the whole run.
    #[inline(always)]
    #[allow(clippy::type_complexity)]
    fn integrate_cycles<R: Real + Bounded, F: Stepper<R>, S: Sink<R>>(
        &self,
        x: &mut [R; NUM_STATES],
        sink: &mut S,
        step: &F,
        retired: &mut u32,
        cycles: std::ops::Range<usize>,
        first_recorded_cycle: usize,
    ) -> Result<(), ([R; NUM_STATES], usize, std::ops::Range<usize>)> {
        let n = self.act.steps_per_cycle();
        for c in cycles {
            let mut j0 = 0;
            while j0 < n {
                let j1 = (j0 + CHECK_EVERY).min(n);
                let saved = *x;
                if c >= first_recorded_cycle {
                    let mut y = [R::splat(0.0); NUM_OUTPUTS];
                    let s0 = (c - first_recorded_cycle) * n;
                    for j in j0..j1 {
                        sink.state(s0 + j, x);
                        step.step(x, j, &mut y);
                        sink.outputs(s0 + j, &y);
                    }
                } else {
                    let mut y = [R::splat(0.0); NUM_OUTPUTS];
                    for j in j0..j1 {
                        step.step(x, j, &mut y);
                    }
                }
                if !R::check_chunk(x, retired) {
                    return Err((saved, c * n + j0, j0..j1));
                }
                j0 = j1;
            }
        }
        Ok(())
    }

    /// Re-steps, alone and checking every step, a chunk that ended out of bounds.
    #[cold]
    fn locate_divergence(
        &self,
        params: &ParameterSet,
        mut x: State,
        first_step: usize,
        phases: std::ops::Range<usize>,
    ) -> Diverged {
        let model = Model::new(params, self.config.dt);
        let mut y = [0.0; NUM_OUTPUTS];
        let last = phases.end - 1;
        for j in phases.clone() {
            with_stepper!(self, &model, |step| step.step(&mut x, j, &mut y));
            if !in_bounds(&x) || j == last {
                let k = first_step + (j - phases.start);
                let (i, value) = first_out_of_bounds(&x);
                return Diverged {
                    step: k,
                    time: (k + 1) as f64 * self.config.dt,
                    variable: TRACING_NAMES[i],
                    value,
                    no_orbit: None,
                };
            }
        }
        unreachable!("a chunk has at least one step")
    }
}

/// The bounds check after a chunk of steps.
trait Bounded: Sized {
    /// Whether stepping may go on. A single run stops at its first chunk out of bounds. In a
    /// batch, a lane out of bounds is retired instead: its bit is set in `retired` and its
    /// state reset to the (finite) initial state, so that it cannot disturb anything while the
    /// other lanes go on; it is run again alone afterwards to name its exact step.
    fn check_chunk(x: &mut [Self; NUM_STATES], retired: &mut u32) -> bool;
}

impl Bounded for f64 {
    #[inline(always)]
    fn check_chunk(x: &mut State, _retired: &mut u32) -> bool {
        in_bounds(x)
    }
}

macro_rules! lanes_bounded {
    ($($t:ty),*) => {$(
        impl Bounded for $t {
            #[inline(always)]
            fn check_chunk(x: &mut [Self; NUM_STATES], retired: &mut u32) -> bool {
                check_lanes(x, retired)
            }
        }
    )*};
}
lanes_bounded!(Lanes);
#[cfg(target_arch = "x86_64")]
lanes_bounded!(crate::model::wide::Avx512x8, crate::model::wide::Avx2x8);

/// A batch never stops: its lanes out of bounds are retired (see [`Bounded`]).
#[inline(always)]
fn check_lanes<W: LaneVec>(x: &mut [W; NUM_STATES], retired: &mut u32) -> bool {
    let mut ok = true;
    let mut v = [0.0; MAX_WIDTH];
    for i in 0..NUM_STATES {
        x[i].store(&mut v);
        for l in 0..W::WIDTH {
            ok &= v[l].abs() <= BOUNDS[i];
        }
    }
    if !ok {
        retire(x, retired);
    }
    true
}

#[cold]
#[inline(never)]
fn retire<W: LaneVec>(x: &mut [W; NUM_STATES], retired: &mut u32) {
    let x0 = initial_state();
    let arrays: Vec<[f64; MAX_WIDTH]> = x
        .iter()
        .map(|v| {
            let mut a = [0.0; MAX_WIDTH];
            v.store(&mut a);
            a
        })
        .collect();
    for l in 0..W::WIDTH {
        let lane: State = std::array::from_fn(|i| arrays[i][l]);
        if !in_bounds(&lane) {
            *retired |= 1 << l;
        }
    }
    for (i, v) in x.iter_mut().enumerate() {
        let mut a = arrays[i];
        for l in 0..W::WIDTH {
            if *retired & (1 << l) != 0 {
                a[l] = x0[i];
            }
        }
        *v = W::from_fn(|l| a[l]);
    }
}

/// Steps between bounds checks: a divergence is found within this many steps, then
/// located exactly.
pub const CHECK_EVERY: usize = 25;

/// Runs one parameter set once (a convenience for one-off runs).
pub fn simulate(params: &ParameterSet, config: &SimConfig) -> Result<Tracings, ConfigOrDiverged> {
    let sim = Simulator::new(*config)?;
    Ok(sim.run(params)?)
}

/// Either a bad configuration or a diverged run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigOrDiverged {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Diverged(#[from] Diverged),
}
