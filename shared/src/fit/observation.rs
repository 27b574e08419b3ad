//! Observation sets: which tracings a clinician (or a test case) sees (MODEL.md §6).

use serde::{Deserialize, Serialize};

use crate::model::tracings::{NUM_TRACINGS, TRACING_NAMES, tr, tracing_index};

/// Test case B: 14 Doppler flows and the umbilical-vein pressure.
pub const SET_B: [usize; 15] = [
    tr::Q_AA,
    tr::Q_ADUC,
    tr::Q_APOL,
    tr::p_UV,
    tr::Q_MITR,
    tr::Q_TRIC,
    tr::Q_ARCO,
    tr::Q_AODT,
    tr::Q_MCA,
    tr::Q_SVC,
    tr::Q_IVC,
    tr::Q_KID,
    tr::Q_AOM,
    tr::Q_VDUC,
    tr::Q_FO,
];

/// Test case C: the five heart-side flows and the umbilical-vein pressure.
pub const SET_C: [usize; 6] = [
    tr::Q_AA,
    tr::Q_ADUC,
    tr::Q_APOL,
    tr::p_UV,
    tr::Q_MITR,
    tr::Q_TRIC,
];

/// Which of the 59 tracings are observed.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub enum ObservationSet {
    /// All 59 tracings.
    A,
    /// The 15 of [`SET_B`].
    B,
    /// The 6 of [`SET_C`].
    C,
    /// Any subset, by tracing index (e.g. the columns of a measured CSV).
    Custom(Vec<usize>),
}

impl ObservationSet {
    /// Parses `A`, `B` or `C` (case-insensitive).
    pub fn from_case(case: &str) -> Option<Self> {
        match case.to_ascii_uppercase().as_str() {
            "A" => Some(Self::A),
            "B" => Some(Self::B),
            "C" => Some(Self::C),
            _ => None,
        }
    }

    /// From tracing names; the error is the first unknown name.
    pub fn from_names<S: AsRef<str>>(names: &[S]) -> Result<Self, String> {
        names
            .iter()
            .map(|n| tracing_index(n.as_ref()).ok_or_else(|| n.as_ref().to_string()))
            .collect::<Result<Vec<_>, _>>()
            .map(Self::Custom)
    }

    /// Observed tracing indices, in the order they are compared.
    pub fn indices(&self) -> Vec<usize> {
        match self {
            Self::A => (0..NUM_TRACINGS).collect(),
            Self::B => SET_B.to_vec(),
            Self::C => SET_C.to_vec(),
            Self::Custom(v) => v.clone(),
        }
    }

    /// Observed tracing names.
    pub fn names(&self) -> Vec<&'static str> {
        self.indices()
            .into_iter()
            .map(|i| TRACING_NAMES[i])
            .collect()
    }

    /// Whether tracing `i` is observed.
    pub fn contains(&self, i: usize) -> bool {
        self.indices().contains(&i)
    }

    /// A short label: `A`, `B`, `C` or `custom(n)`.
    pub fn label(&self) -> String {
        match self {
            Self::A => "A".into(),
            Self::B => "B".into(),
            Self::C => "C".into(),
            Self::Custom(v) => format!("custom({})", v.len()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_and_nesting() {
        assert_eq!(ObservationSet::A.indices().len(), 59);
        assert_eq!(ObservationSet::B.indices().len(), 15);
        assert_eq!(ObservationSet::C.indices().len(), 6);
        // C is a subset of B.
        for i in SET_C {
            assert!(SET_B.contains(&i));
        }
        assert_eq!(ObservationSet::C.names()[3], "p_UV");
        assert!(ObservationSet::from_names(&["Q_AA", "Q_XX"]).is_err());
    }
}
