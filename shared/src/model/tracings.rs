//! The 59 tracings of the model (MODEL.md §3): 29 differential states followed by the
//! 30 algebraic outputs, and the recorded samples of a run.

macro_rules! tracing_names {
    ($($idx:literal $name:ident, $unit:literal;)*) => {
        /// Index constants of the 59 tracings, in MODEL.md §3 order.
        #[allow(non_upper_case_globals)]
        pub mod tr {
            $(pub const $name: usize = $idx;)*
        }
        /// The 59 tracing names in MODEL.md §3 order (states D1–D29, then outputs A1–A30).
        pub const TRACING_NAMES: [&str; NUM_TRACINGS] = [$(stringify!($name)),*];
        /// Unit of each tracing: mmHg, ml/s or ml.
        pub const TRACING_UNITS: [&str; NUM_TRACINGS] = [$($unit),*];
    };
}

/// Number of differential states (D1–D29).
pub const NUM_STATES: usize = 29;
/// Number of algebraic outputs (A1–A30).
pub const NUM_OUTPUTS: usize = 30;
/// Number of tracings: states then outputs.
pub const NUM_TRACINGS: usize = NUM_STATES + NUM_OUTPUTS;

tracing_names! {
    0 p_AO1, "mmHg"; 1 Q_AA, "ml/s"; 2 p_AO2, "mmHg"; 3 Q_AO12, "ml/s"; 4 p_AO3, "mmHg";
    5 p_AO4, "mmHg"; 6 p_PA2, "mmHg"; 7 Q_APOL, "ml/s"; 8 p_LUNG, "mmHg"; 9 Q_ADUC, "ml/s";
    10 p_BR, "mmHg"; 11 p_SVC, "mmHg"; 12 p_UB, "mmHg"; 13 p_IVC, "mmHg"; 14 p_HE, "mmHg";
    15 p_INTE, "mmHg"; 16 p_VRE, "mmHg"; 17 p_PLAC, "mmHg"; 18 p_LEG, "mmHg"; 19 p_UV, "mmHg";
    20 p_CA, "mmHg"; 21 p_AA, "mmHg"; 22 p_PA1, "mmHg"; 23 V_LV, "ml"; 24 V_LA, "ml";
    25 Q_MITR, "ml/s"; 26 V_RV, "ml"; 27 V_RA, "ml"; 28 Q_TRIC, "ml/s";
    29 Q_ARCO, "ml/s"; 30 Q_AODT, "ml/s"; 31 Q_AO34, "ml/s"; 32 Q_PA21, "ml/s";
    33 Q_LUNG, "ml/s"; 34 Q_MCA, "ml/s"; 35 Q_BR, "ml/s"; 36 Q_SVC, "ml/s"; 37 Q_AO13, "ml/s";
    38 Q_UB, "ml/s"; 39 Q_HE, "ml/s"; 40 Q_IVC, "ml/s"; 41 Q_UV1, "ml/s"; 42 Q_AO32, "ml/s";
    43 Q_AO33, "ml/s"; 44 Q_INTE, "ml/s"; 45 Q_KID, "ml/s"; 46 Q_VRE, "ml/s"; 47 Q_AOM, "ml/s";
    48 Q_PLAC, "ml/s"; 49 Q_AO41, "ml/s"; 50 Q_LEG, "ml/s"; 51 Q_VDUC, "ml/s"; 52 Q_FO, "ml/s";
    53 p_LV, "mmHg"; 54 Q_LV, "ml/s"; 55 p_LA, "mmHg"; 56 p_RV, "mmHg"; 57 Q_RV, "ml/s";
    58 p_RA, "mmHg";
}

/// Index of a tracing by its exact name.
pub fn tracing_index(name: &str) -> Option<usize> {
    TRACING_NAMES.iter().position(|n| *n == name)
}

/// Pulsatility index of a tracing, PI = (max − min) / mean (the paper's §2.3).
///
/// The mean of a flow that changes sign can be near zero; the PI is then large, and it is
/// what it is: no clamping.
pub fn pulsatility_index(series: &[f64]) -> f64 {
    let s = SeriesStats::of(series);
    (s.max - s.min) / s.mean
}

/// Mean, minimum and maximum of a series.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct SeriesStats {
    pub mean: f64,
    pub min: f64,
    pub max: f64,
}

impl SeriesStats {
    pub fn of(series: &[f64]) -> Self {
        let mut min = f64::INFINITY;
        let mut max = f64::NEG_INFINITY;
        let mut sum = 0.0;
        for &v in series {
            min = min.min(v);
            max = max.max(v);
            sum += v;
        }
        Self {
            mean: sum / series.len() as f64,
            min,
            max,
        }
    }
}

/// The recorded samples of a run: for each of the 59 tracings a contiguous series
/// (structure of arrays), sampled every `dt` from step `first_step`.
#[derive(Debug, Clone, PartialEq)]
pub struct Tracings {
    /// Time step between samples, s.
    pub dt: f64,
    /// Step index of the first sample (its time is `first_step · dt`).
    pub first_step: usize,
    /// Samples per tracing.
    pub samples: usize,
    /// Samples in one cardiac cycle.
    pub samples_per_cycle: usize,
    data: Vec<f64>,
    /// The state after the last step (at the end of the last cycle).
    pub final_state: [f64; NUM_STATES],
    /// Under the periodic solver, the cycles integrated to find the orbit (the recorded one
    /// included); `None` under the paper's scheme.
    pub cycles_to_orbit: Option<u32>,
}

impl Tracings {
    pub(crate) fn new(
        dt: f64,
        first_step: usize,
        samples: usize,
        samples_per_cycle: usize,
        data: Vec<f64>,
        final_state: [f64; NUM_STATES],
    ) -> Self {
        debug_assert_eq!(data.len(), samples * NUM_TRACINGS);
        Self {
            dt,
            first_step,
            samples,
            samples_per_cycle,
            data,
            final_state,
            cycles_to_orbit: None,
        }
    }

    /// All recorded samples of tracing `i` (see [`tr`]).
    pub fn series(&self, i: usize) -> &[f64] {
        &self.data[i * self.samples..(i + 1) * self.samples]
    }

    /// The samples of the last recorded cycle of tracing `i`.
    pub fn last_cycle(&self, i: usize) -> &[f64] {
        let s = self.series(i);
        &s[s.len() - self.samples_per_cycle..]
    }

    /// A tracing by name.
    pub fn by_name(&self, name: &str) -> Option<&[f64]> {
        tracing_index(name).map(|i| self.series(i))
    }

    /// Time of sample `k`, s since the start of the simulation.
    pub fn time(&self, k: usize) -> f64 {
        (self.first_step + k) as f64 * self.dt
    }

    /// Number of recorded cycles.
    pub fn cycles(&self) -> usize {
        self.samples / self.samples_per_cycle
    }
}
