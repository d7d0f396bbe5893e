//! Reading our own JSON back: serde_json writes a non-finite float as `null` (JSON has no NaN),
//! so a field that may hold NaN (a percentile of nothing, a metric of no frames) reads `null`
//! back as NaN. Used as `#[serde(deserialize_with = "crate::io::json::nan")]`.

use serde::{Deserialize, Deserializer};

/// A float, `null` read as NaN.
pub fn nan<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// A pair of floats, each `null` read as NaN.
pub fn nan_pair<'de, D: Deserializer<'de>>(d: D) -> Result<[f64; 2], D::Error> {
    let [a, b] = <[Option<f64>; 2]>::deserialize(d)?;
    Ok([a.unwrap_or(f64::NAN), b.unwrap_or(f64::NAN)])
}

#[cfg(test)]
mod tests {
    #[derive(serde::Serialize, serde::Deserialize)]
    struct Figures {
        #[serde(deserialize_with = "super::nan")]
        p50: f64,
        #[serde(deserialize_with = "super::nan_pair")]
        q: [f64; 2],
    }

    #[test]
    fn a_nan_written_as_null_reads_back_as_nan() {
        let text = serde_json::to_string(&Figures {
            p50: f64::NAN,
            q: [1.5, f64::NAN],
        })
        .unwrap();
        assert_eq!(text, r#"{"p50":null,"q":[1.5,null]}"#);
        let back: Figures = serde_json::from_str(&text).unwrap();
        assert!(back.p50.is_nan() && back.q[0] == 1.5 && back.q[1].is_nan());
    }
}
