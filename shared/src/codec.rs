//! The binary encoding of results, PSI states and jobs between the farm's processes and in
//! its store: CBOR, which keeps every f64 exactly, NaN and ±∞ included (JSON writes them as
//! `null` and cannot read them back, so a diverged start point's state would be lost).

use serde::Serialize;
use serde::de::DeserializeOwned;

/// Why bytes could not be decoded.
#[derive(Debug, thiserror::Error)]
#[error("{what}: {message}")]
pub struct DecodeError {
    pub what: String,
    pub message: String,
}

/// The CBOR bytes of `value`.
pub fn to_bytes<T: Serialize + ?Sized>(value: &T) -> Vec<u8> {
    let mut out = Vec::new();
    ciborium::into_writer(value, &mut out).expect("plain data encodes into a Vec");
    out
}

/// Decodes CBOR bytes; `what` names them in the error.
pub fn from_bytes<T: DeserializeOwned>(bytes: &[u8], what: &str) -> Result<T, DecodeError> {
    ciborium::from_reader(bytes).map_err(|e| DecodeError {
        what: what.to_string(),
        message: e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_f64_survives_nan_and_infinities_included() {
        let v = vec![
            0.1,
            -0.0,
            f64::MIN_POSITIVE,
            f64::MAX,
            1e-310, // subnormal
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NAN,
        ];
        let back: Vec<f64> = from_bytes(&to_bytes(&v), "v").unwrap();
        assert_eq!(back.len(), v.len());
        for (a, b) in v.iter().zip(&back) {
            assert!(a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan()));
        }
        // JSON, for comparison, loses them.
        let json = serde_json::to_string(&v).unwrap();
        assert!(serde_json::from_str::<Vec<f64>>(&json).is_err());
        let e = from_bytes::<Vec<f64>>(b"\xff\x00", "the row").unwrap_err();
        assert!(e.to_string().starts_with("the row: "), "{e}");
    }
}
