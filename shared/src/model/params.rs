//! The 72 named parameters of the lumped model (MODEL.md §1) and the reference fetus.
//!
//! Units: R in mmHg·s/ml, C in ml/mmHg, L in mmHg·s²/ml, K in mmHg·s²/ml² (K_FO in
//! mmHg·(s/ml)^β, `beta_FO` dimensionless), U in mmHg, E in mmHg/ml, R_v in mmHg·s/ml,
//! atrial C_a in ml/mmHg.

use std::collections::BTreeMap;
use std::fmt;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::ParamError;

macro_rules! parameters {
    ($($idx:literal $name:ident = $value:literal, $unit:literal, $doc:literal;)*) => {
        /// Index constants, one per parameter, in MODEL.md §1 order.
        #[allow(non_upper_case_globals)]
        pub mod p {
            $(#[doc = $doc] pub const $name: usize = $idx;)*
        }
        /// The 72 names, exactly as MODEL.md spells them.
        pub const NAMES: [&str; NUM_PARAMS] = [$(stringify!($name)),*];
        /// The reference ("target") values of the healthy 3 kg term fetus at 140 bpm.
        pub const REFERENCE: [f64; NUM_PARAMS] = [$($value),*];
        /// The unit of each parameter.
        pub const UNITS: [&str; NUM_PARAMS] = [$($unit),*];
    };
}

/// Number of model parameters.
pub const NUM_PARAMS: usize = 72;

parameters! {
    0 C_AA = 0.05, "ml/mmHg", "Compliance of the ascending aorta.";
    1 C_AO1 = 0.08, "ml/mmHg", "Compliance of the aortic arch.";
    2 C_AO2 = 0.07, "ml/mmHg", "Compliance of the thoracic descending aorta.";
    3 C_AO3 = 0.04, "ml/mmHg", "Compliance of the abdominal descending aorta.";
    4 C_AO4 = 0.05, "ml/mmHg", "Compliance of the femoral bifurcation.";
    5 C_PA1 = 0.08, "ml/mmHg", "Compliance of the main pulmonary artery.";
    6 C_PA2 = 0.08, "ml/mmHg", "Compliance of the pulmonary arteries.";
    7 C_LUNG = 0.4, "ml/mmHg", "Compliance of the lungs.";
    8 C_CA = 0.01, "ml/mmHg", "Compliance of the cerebral arteries.";
    9 C_BR = 0.3, "ml/mmHg", "Compliance of the brain.";
    10 C_UB = 0.85, "ml/mmHg", "Compliance of the upper body.";
    11 C_SVC = 1.0, "ml/mmHg", "Compliance of the superior vena cava.";
    12 C_IVC = 0.6, "ml/mmHg", "Compliance of the inferior vena cava.";
    13 C_HE = 3.0, "ml/mmHg", "Compliance of the liver.";
    14 C_INTE = 0.25, "ml/mmHg", "Compliance of the intestinal circulation.";
    15 C_VRE = 0.02, "ml/mmHg", "Compliance of the renal veins.";
    16 C_PLAC = 1.5, "ml/mmHg", "Compliance of the placenta.";
    17 C_LEG = 4.0, "ml/mmHg", "Compliance of the lower limbs.";
    18 C_UV = 0.3, "ml/mmHg", "Compliance of the umbilical vein.";
    19 L_AA = 0.002, "mmHg·s²/ml", "Inertance of the ascending aorta.";
    20 L_CARO = 0.08, "mmHg·s²/ml", "Inertance of the carotid path.";
    21 L_PA = 0.002, "mmHg·s²/ml", "Inertance of the pulmonary artery.";
    22 L_DA = 0.006, "mmHg·s²/ml", "Inertance of the ductus arteriosus.";
    23 L_Li = 0.0016, "mmHg·s²/ml", "Inertance of the mitral valve.";
    24 L_Ri = 0.0016, "mmHg·s²/ml", "Inertance of the tricuspid valve.";
    25 R_AA = 0.12, "mmHg·s/ml", "Resistance of the ascending aorta.";
    26 R_CARO = 0.3, "mmHg·s/ml", "Resistance of the carotid path.";
    27 R_PA = 0.07, "mmHg·s/ml", "Resistance of the pulmonary artery.";
    28 R_DA = 0.01, "mmHg·s/ml", "Linear resistance of the ductus arteriosus.";
    29 R_ISTHM = 0.4, "mmHg·s/ml", "Resistance of the aortic isthmus.";
    30 R_DTAO = 0.04, "mmHg·s/ml", "Resistance of the thoracic descending aorta.";
    31 R_DAAO = 0.06, "mmHg·s/ml", "Resistance of the abdominal descending aorta.";
    32 R_LUNG = 13.5, "mmHg·s/ml", "Resistance of the pulmonary arterial bed.";
    33 R_LA = 2.0, "mmHg·s/ml", "Resistance from the lungs to the left atrium.";
    34 R_MCA = 3.0, "mmHg·s/ml", "Resistance of the middle cerebral artery.";
    35 R_BR = 8.5, "mmHg·s/ml", "Resistance of the brain.";
    36 R_SVC = 0.2, "mmHg·s/ml", "Resistance of the superior vena cava.";
    37 R_UBA = 8.0, "mmHg·s/ml", "Arterial resistance of the upper body.";
    38 R_UBV = 4.9, "mmHg·s/ml", "Venous resistance of the upper body.";
    39 R_HV = 0.16, "mmHg·s/ml", "Resistance of the hepatic veins.";
    40 R_IVC = 0.12, "mmHg·s/ml", "Resistance of the inferior vena cava.";
    41 R_HA = 0.5, "mmHg·s/ml", "Resistance from the umbilical vein to the liver (A13).";
    42 R_ELG = 81.0, "mmHg·s/ml", "Resistance from the aorta to the liver (A14).";
    43 R_MEA = 34.0, "mmHg·s/ml", "Resistance of the mesenteric arteries.";
    44 R_PORV = 7.0, "mmHg·s/ml", "Resistance of the portal vein.";
    45 R_REA = 3.5, "mmHg·s/ml", "Resistance of the renal arteries.";
    46 R_REV = 14.0, "mmHg·s/ml", "Resistance of the renal veins.";
    47 R_UA = 3.9, "mmHg·s/ml", "Resistance of the umbilical arteries.";
    48 R_PLAC = 3.4, "mmHg·s/ml", "Resistance of the placenta.";
    49 R_FA = 3.5, "mmHg·s/ml", "Resistance of the femoral arteries.";
    50 R_FV = 0.6, "mmHg·s/ml", "Resistance of the femoral veins.";
    51 R_DV = 1.3, "mmHg·s/ml", "Linear resistance of the ductus venosus.";
    52 K_DA = 0.009, "mmHg·s²/ml²", "Quadratic loss of the ductus arteriosus.";
    53 K_Li = 0.002, "mmHg·s²/ml²", "Quadratic loss of the mitral valve.";
    54 K_Ri = 0.002, "mmHg·s²/ml²", "Quadratic loss of the tricuspid valve.";
    55 K_DV = 0.26, "mmHg·s²/ml²", "Quadratic loss of the ductus venosus.";
    56 K_FO = 0.4, "mmHg·(s/ml)^β", "Loss coefficient of the foramen ovale.";
    57 K_LO = 0.001, "mmHg·s²/ml²", "Quadratic loss of the aortic valve.";
    58 K_RO = 0.001, "mmHg·s²/ml²", "Quadratic loss of the pulmonary valve.";
    59 beta_FO = 0.625, "1", "Exponent of the foramen-ovale pressure-flow law.";
    60 U_LO = 40.0, "mmHg", "Isovolumic pressure generator of the left ventricle.";
    61 E_diaL = 0.3, "mmHg/ml", "Diastolic elastance of the left ventricle.";
    62 E_sysL = 3.0, "mmHg/ml", "Systolic elastance of the left ventricle.";
    63 R_vL = 0.08, "mmHg·s/ml", "Viscous resistance of the left myocardium.";
    64 U_aLO = 3.0, "mmHg", "Contraction pressure of the left atrium.";
    65 C_aL = 1.0, "ml/mmHg", "Compliance of the left atrium.";
    66 U_RO = 40.0, "mmHg", "Isovolumic pressure generator of the right ventricle.";
    67 E_diaR = 0.3, "mmHg/ml", "Diastolic elastance of the right ventricle.";
    68 E_sysR = 3.0, "mmHg/ml", "Systolic elastance of the right ventricle.";
    69 R_vR = 0.08, "mmHg·s/ml", "Viscous resistance of the right myocardium.";
    70 U_aRO = 3.0, "mmHg", "Contraction pressure of the right atrium.";
    71 C_aR = 2.0, "ml/mmHg", "Compliance of the right atrium.";
}

/// The clinically key twelve (the paper's Tables 3 and 4), in the paper's row order.
pub const KEY_PARAMS: [usize; 12] = [
    p::R_BR,
    p::R_PLAC,
    p::R_DV,
    p::K_DV,
    p::C_BR,
    p::C_PLAC,
    p::U_LO,
    p::U_RO,
    p::E_sysR,
    p::E_diaR,
    p::E_sysL,
    p::E_diaL,
];

/// Index of a parameter by its exact name.
pub fn index_of(name: &str) -> Option<usize> {
    NAMES.iter().position(|n| *n == name)
}

/// A complete, valid set of the 72 parameters: every value finite and strictly positive.
///
/// The only way to build one is through a constructor that checks this, so a model run
/// never sees an invalid value.
#[derive(Clone, Copy, PartialEq)]
pub struct ParameterSet {
    values: [f64; NUM_PARAMS],
}

impl ParameterSet {
    /// The reference fetus of MODEL.md §1.
    pub fn reference() -> Self {
        Self { values: REFERENCE }
    }

    /// Values in MODEL.md §1 order; errors name the first invalid parameter.
    pub fn from_values(values: [f64; NUM_PARAMS]) -> Result<Self, ParamError> {
        for (i, &v) in values.iter().enumerate() {
            check_value(NAMES[i], v)?;
        }
        Ok(Self { values })
    }

    /// From a slice of exactly 72 values.
    pub fn from_slice(values: &[f64]) -> Result<Self, ParamError> {
        let arr: [f64; NUM_PARAMS] = values.try_into().map_err(|_| ParamError::WrongCount {
            expected: NUM_PARAMS,
            got: values.len(),
        })?;
        Self::from_values(arr)
    }

    /// All 72 values in MODEL.md §1 order.
    pub fn values(&self) -> &[f64; NUM_PARAMS] {
        &self.values
    }

    /// Value by index (see [`p`]).
    pub fn get(&self, index: usize) -> f64 {
        self.values[index]
    }

    /// Value by name.
    pub fn get_by_name(&self, name: &str) -> Result<f64, ParamError> {
        index_of(name)
            .map(|i| self.values[i])
            .ok_or_else(|| ParamError::UnknownName(name.to_string()))
    }

    /// Sets one value by index; the value must be finite and positive.
    pub fn set(&mut self, index: usize, value: f64) -> Result<(), ParamError> {
        check_value(NAMES[index], value)?;
        self.values[index] = value;
        Ok(())
    }

    /// Sets one value by name.
    pub fn set_by_name(&mut self, name: &str, value: f64) -> Result<(), ParamError> {
        let i = index_of(name).ok_or_else(|| ParamError::UnknownName(name.to_string()))?;
        self.set(i, value)
    }

    /// Applies `NAME=VALUE` overrides, as given on a command line.
    pub fn apply_overrides<S: AsRef<str>>(&mut self, overrides: &[S]) -> Result<(), ParamError> {
        for o in overrides {
            let o = o.as_ref();
            let (name, value) = o
                .split_once('=')
                .ok_or_else(|| ParamError::BadOverride(o.to_string()))?;
            let name = name.trim();
            let value: f64 = value.trim().parse().map_err(|_| ParamError::NotANumber {
                name: name.to_string(),
                text: value.trim().to_string(),
            })?;
            self.set_by_name(name, value)?;
        }
        Ok(())
    }

    /// Name → value, in MODEL.md order when iterated by index; a sorted map for files.
    pub fn to_map(&self) -> BTreeMap<String, f64> {
        NAMES
            .iter()
            .zip(self.values.iter())
            .map(|(n, v)| (n.to_string(), *v))
            .collect()
    }

    /// Starts from `base` and sets every name in `map`; unknown names and bad values are errors.
    pub fn from_map_over(base: &Self, map: &BTreeMap<String, f64>) -> Result<Self, ParamError> {
        let mut out = *base;
        for (name, &v) in map {
            out.set_by_name(name, v)?;
        }
        Ok(out)
    }

    /// Parses a TOML document of `NAME = value` lines (a table `[parameters]` is also
    /// accepted). Names not given keep their reference value.
    pub fn from_toml_str(text: &str) -> Result<Self, ParamError> {
        let table: toml::Table = text
            .parse()
            .map_err(|e: toml::de::Error| ParamError::Parse(e.to_string()))?;
        let table = match table.get("parameters") {
            Some(toml::Value::Table(t)) if table.len() == 1 => t.clone(),
            _ => table,
        };
        let mut out = Self::reference();
        for (name, value) in &table {
            let v = match value {
                toml::Value::Float(f) => *f,
                toml::Value::Integer(i) => *i as f64,
                other => {
                    return Err(ParamError::NotANumber {
                        name: name.clone(),
                        text: other.to_string(),
                    });
                }
            };
            out.set_by_name(name, v)?;
        }
        Ok(out)
    }

    /// Reads a parameter file (see [`Self::from_toml_str`]); errors name the file.
    pub fn load(path: &Path) -> Result<Self, ParamError> {
        let text = crate::files::read_text(path, crate::limits::MAX_TRUTH_BYTES)
            .map_err(ParamError::File)?;
        Self::from_toml_str(crate::files::strip_bom(&text)).map_err(|e| ParamError::InFile {
            path: path.display().to_string(),
            source: Box::new(e),
        })
    }

    /// All 72 parameters as TOML, in MODEL.md order, with units as comments.
    pub fn to_toml_string(&self) -> String {
        let mut s = format!(
            "# fetalfarm parameter set: {NUM_PARAMS} parameters of the lumped fetal model\n"
        );
        for i in 0..NUM_PARAMS {
            s.push_str(&format!(
                "{} = {:?}  # {}\n",
                NAMES[i], self.values[i], UNITS[i]
            ));
        }
        s
    }

    /// Writes [`Self::to_toml_string`] to a file.
    pub fn save(&self, path: &Path) -> std::io::Result<()> {
        std::fs::write(path, self.to_toml_string())
    }
}

fn check_value(name: &str, v: f64) -> Result<(), ParamError> {
    if !v.is_finite() {
        Err(ParamError::NonFinite {
            name: name.to_string(),
            value: v,
        })
    } else if v <= 0.0 {
        Err(ParamError::NotPositive {
            name: name.to_string(),
            value: v,
        })
    } else {
        Ok(())
    }
}

impl Default for ParameterSet {
    fn default() -> Self {
        Self::reference()
    }
}

impl fmt::Debug for ParameterSet {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_map()
            .entries(NAMES.iter().zip(self.values.iter()))
            .finish()
    }
}

impl Serialize for ParameterSet {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeMap;
        let mut m = s.serialize_map(Some(NUM_PARAMS))?;
        for i in 0..NUM_PARAMS {
            m.serialize_entry(NAMES[i], &self.values[i])?;
        }
        m.end()
    }
}

impl<'de> Deserialize<'de> for ParameterSet {
    /// A map of all 72 names; a missing name is an error (a stored result is complete).
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let map = BTreeMap::<String, f64>::deserialize(d)?;
        if let Some(missing) = NAMES.iter().find(|n| !map.contains_key(**n)) {
            return Err(serde::de::Error::custom(format!(
                "parameter {missing} is missing"
            )));
        }
        Self::from_map_over(&Self::reference(), &map).map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seventy_two_distinct_names_with_group_counts() {
        let mut names = NAMES.to_vec();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), 72);
        let count = |prefix: &str| NAMES.iter().filter(|n| n.starts_with(prefix)).count();
        // 19 vascular compliances + 2 atrial ones (C_aL, C_aR).
        assert_eq!(count("C_"), 21);
        assert_eq!(count("L_"), 6);
        assert_eq!(count("R_"), 29); // 27 vascular + R_vL, R_vR
        assert_eq!(count("K_"), 7);
        assert_eq!(NAMES[p::beta_FO], "beta_FO");
        assert_eq!(REFERENCE[p::K_DV], 0.26);
    }

    #[test]
    fn toml_round_trip_is_exact() {
        let mut ps = ParameterSet::reference();
        ps.set(p::R_BR, 9.123456789012345).unwrap();
        let back = ParameterSet::from_toml_str(&ps.to_toml_string()).unwrap();
        assert_eq!(back, ps);
    }

    #[test]
    fn errors_name_the_culprit() {
        let e = ParameterSet::from_toml_str("R_XX = 1.0").unwrap_err();
        assert!(e.to_string().contains("R_XX"), "{e}");
        let e = ParameterSet::from_toml_str("C_BR = -0.3").unwrap_err();
        assert!(e.to_string().contains("C_BR"), "{e}");
        let e = ParameterSet::from_toml_str("C_BR = 0").unwrap_err();
        assert!(e.to_string().contains("C_BR"), "{e}");
        let e = ParameterSet::from_toml_str("C_BR = nan").unwrap_err();
        assert!(e.to_string().contains("C_BR"), "{e}");
        let e = ParameterSet::from_toml_str("C_BR = \"big\"").unwrap_err();
        assert!(e.to_string().contains("C_BR"), "{e}");
        let e = ParameterSet::from_toml_str("C_BR = = 3").unwrap_err();
        assert!(matches!(e, ParamError::Parse(_)), "{e}");
        let mut ps = ParameterSet::reference();
        let e = ps.apply_overrides(&["K_DV=abc"]).unwrap_err();
        assert!(e.to_string().contains("K_DV"), "{e}");
        let e = ps.apply_overrides(&["K_DV"]).unwrap_err();
        assert!(e.to_string().contains("K_DV"), "{e}");
        ps.apply_overrides(&["K_DV = 0.3"]).unwrap();
        assert_eq!(ps.get(p::K_DV), 0.3);
    }

    #[test]
    fn json_requires_all_names() {
        let ps = ParameterSet::reference();
        let js = serde_json::to_string(&ps).unwrap();
        let back: ParameterSet = serde_json::from_str(&js).unwrap();
        assert_eq!(back, ps);
        let e = serde_json::from_str::<ParameterSet>("{\"R_BR\": 1.0}").unwrap_err();
        assert!(e.to_string().contains("missing"), "{e}");
    }
}
