//! Per-key normalisation of state and action vectors from dataset statistics, recorded so that
//! inference applies exactly what training saw (it is saved next to every checkpoint).

use serde::{Deserialize, Serialize};

use crate::DataError;
use crate::embodiment::{Embodiment, Encoding, Key};
use crate::lerobot::{FeatureStats, Modality, Slice};

/// One key's transform: where it sits in the raw vector, and its statistics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KeyTransform {
    pub name: String,
    pub start: usize,
    pub end: usize,
    pub encoding: Encoding,
    /// Per dimension: mean (mean-std) or min (min-max); empty for sin/cos.
    pub a: Vec<f64>,
    /// Per dimension: std (mean-std) or max (min-max); empty for sin/cos.
    pub b: Vec<f64>,
}

impl KeyTransform {
    fn encode_into(&self, raw: &[f32], out: &mut Vec<f32>) {
        let x = &raw[self.start..self.end];
        match self.encoding {
            Encoding::SinCos => {
                out.extend(x.iter().map(|v| v.sin()));
                out.extend(x.iter().map(|v| v.cos()));
            }
            Encoding::MeanStd => out.extend(x.iter().zip(self.a.iter().zip(&self.b)).map(
                |(&v, (&m, &s))| {
                    if s == 0.0 {
                        v
                    } else {
                        ((f64::from(v) - m) / s) as f32
                    }
                },
            )),
            Encoding::MinMax => out.extend(x.iter().zip(self.a.iter().zip(&self.b)).map(
                |(&v, (&lo, &hi))| {
                    if hi == lo {
                        0.0
                    } else {
                        (2.0 * (f64::from(v) - lo) / (hi - lo) - 1.0) as f32
                    }
                },
            )),
        }
    }

    /// Inverse of `encode_into` on one key's encoded values.
    fn decode_into(&self, enc: &[f32], out: &mut [f32]) {
        let x = &mut out[self.start..self.end];
        let d = x.len();
        match self.encoding {
            Encoding::SinCos => {
                for i in 0..d {
                    x[i] = enc[i].atan2(enc[d + i]);
                }
            }
            Encoding::MeanStd => {
                for i in 0..d {
                    let (m, s) = (self.a[i], self.b[i]);
                    x[i] = if s == 0.0 {
                        enc[i]
                    } else {
                        (f64::from(enc[i]) * s + m) as f32
                    };
                }
            }
            Encoding::MinMax => {
                for i in 0..d {
                    let (lo, hi) = (self.a[i], self.b[i]);
                    x[i] = ((f64::from(enc[i]) + 1.0) / 2.0 * (hi - lo) + lo) as f32;
                }
            }
        }
    }

    fn width(&self) -> usize {
        self.encoding.width(self.end - self.start)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalizer {
    pub embodiment: String,
    pub embodiment_id: u32,
    pub state: Vec<KeyTransform>,
    pub action: Vec<KeyTransform>,
}

fn transforms(
    what: &str,
    keys: &[Key],
    stats: Option<&FeatureStats>,
    slices: Option<&std::collections::BTreeMap<String, Slice>>,
) -> Result<Vec<KeyTransform>, DataError> {
    let mut offset = 0;
    let mut out = Vec::with_capacity(keys.len());
    for key in keys {
        let (start, end) = match slices.and_then(|s| s.get(&key.name)) {
            Some(s) => (s.start, s.end),
            None => (offset, offset + key.dim()),
        };
        offset = end;
        if end - start != key.dim() {
            return Err(DataError::invalid(format!(
                "{what} key `{}`: modality.json gives {} dims, the embodiment declares {}",
                key.name,
                end - start,
                key.dim()
            )));
        }
        let (a, b) = match key.encoding {
            Encoding::SinCos => (Vec::new(), Vec::new()),
            enc => {
                let stats = stats.ok_or_else(|| {
                    DataError::invalid(format!(
                        "{what} key `{}` needs dataset statistics, none were found",
                        key.name
                    ))
                })?;
                if stats.mean.len() < end {
                    return Err(DataError::invalid(format!(
                        "{what} key `{}` spans dims {start}..{end}, the statistics have {}",
                        key.name,
                        stats.mean.len()
                    )));
                }
                match enc {
                    Encoding::MeanStd => (
                        stats.mean[start..end].to_vec(),
                        stats.std[start..end].to_vec(),
                    ),
                    _ => (
                        stats.min[start..end].to_vec(),
                        stats.max[start..end].to_vec(),
                    ),
                }
            }
        };
        out.push(KeyTransform {
            name: key.name.clone(),
            start,
            end,
            encoding: key.encoding,
            a,
            b,
        });
    }
    Ok(out)
}

impl Normalizer {
    /// Builds the transforms of `embodiment` from whole-dataset statistics of `observation.state`
    /// and `action`; keys are sliced by `modality` when given, else laid out contiguously.
    pub fn from_stats(
        embodiment: &Embodiment,
        state: Option<&FeatureStats>,
        action: Option<&FeatureStats>,
        modality: Option<&Modality>,
    ) -> Result<Normalizer, DataError> {
        Ok(Normalizer {
            embodiment: embodiment.name.clone(),
            embodiment_id: embodiment.id,
            state: transforms(
                "state",
                &embodiment.state,
                state,
                modality.map(|m| &m.state),
            )?,
            action: transforms(
                "action",
                &embodiment.action,
                action,
                modality.map(|m| &m.action),
            )?,
        })
    }

    pub fn state_width(&self) -> usize {
        self.state.iter().map(KeyTransform::width).sum()
    }

    pub fn action_width(&self) -> usize {
        self.action.iter().map(KeyTransform::width).sum()
    }

    fn raw_width(keys: &[KeyTransform]) -> usize {
        keys.iter().map(|k| k.end).max().unwrap_or(0)
    }

    fn encode(what: &str, keys: &[KeyTransform], raw: &[f32]) -> Result<Vec<f32>, DataError> {
        let need = Self::raw_width(keys);
        if raw.len() < need {
            return Err(DataError::invalid(format!(
                "{what} has {} values, expected at least {need}",
                raw.len()
            )));
        }
        let mut out = Vec::new();
        for k in keys {
            k.encode_into(raw, &mut out);
        }
        Ok(out)
    }

    /// Encodes one raw state vector (the dataset's `observation.state` row).
    pub fn encode_state(&self, raw: &[f32]) -> Result<Vec<f32>, DataError> {
        Self::encode("state", &self.state, raw)
    }

    /// Encodes one raw action vector.
    pub fn encode_action(&self, raw: &[f32]) -> Result<Vec<f32>, DataError> {
        Self::encode("action", &self.action, raw)
    }

    /// Maps one encoded action back to raw units (the dataset's `action` layout).
    pub fn decode_action(&self, encoded: &[f32]) -> Result<Vec<f32>, DataError> {
        if encoded.len() < self.action_width() {
            return Err(DataError::invalid(format!(
                "encoded action has {} values, expected {}",
                encoded.len(),
                self.action_width()
            )));
        }
        let mut out = vec![0.0; Self::raw_width(&self.action)];
        let mut at = 0;
        for k in &self.action {
            let w = k.width();
            k.decode_into(&encoded[at..at + w], &mut out);
            at += w;
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::embodiment::{Registry, TABLETOP_HUMANOID};

    fn stats(mean: &[f64], std: &[f64]) -> FeatureStats {
        FeatureStats {
            min: mean.iter().map(|m| m - 1.0).collect(),
            max: mean.iter().map(|m| m + 3.0).collect(),
            mean: mean.to_vec(),
            std: std.to_vec(),
            count: Some(10),
            quantiles: Default::default(),
            image_layout: false,
        }
    }

    #[test]
    fn encode_decode_round_trip() {
        let r = Registry::builtin();
        let e = r.get(TABLETOP_HUMANOID).unwrap();
        let s = stats(&[0.1, 0.2, 0.3, 0.4, 0.5], &[1.0, 2.0, 0.5, 0.0, 0.25]);
        let n = Normalizer::from_stats(e, Some(&s), Some(&s), None).unwrap();
        let raw = [0.5f32, -1.0, 2.0, 0.7, 1.0];
        let enc = n.encode_action(&raw).unwrap();
        assert_eq!(enc.len(), 5);
        assert!((enc[1] - (-1.0 - 0.2) / 2.0).abs() < 1e-6);
        assert_eq!(enc[3], 0.7, "std = 0 passes the raw value through");
        let back = n.decode_action(&enc).unwrap();
        for (a, b) in raw.iter().zip(&back) {
            assert!((a - b).abs() < 1e-6);
        }
        // State: sin/cos of the four joints, then the normalised gripper.
        let st = n.encode_state(&raw).unwrap();
        assert_eq!(st.len(), 9);
        assert!((st[0] - 0.5f32.sin()).abs() < 1e-7 && (st[4] - 0.5f32.cos()).abs() < 1e-7);
        let json = serde_json::to_string(&n).unwrap();
        assert_eq!(serde_json::from_str::<Normalizer>(&json).unwrap(), n);
    }

    #[test]
    fn min_max_and_errors() {
        let mut e = Registry::builtin().get(TABLETOP_HUMANOID).unwrap().clone();
        for k in &mut e.action {
            k.encoding = Encoding::MinMax;
        }
        let s = stats(&[0.0; 5], &[1.0; 5]);
        let n = Normalizer::from_stats(&e, Some(&s), Some(&s), None).unwrap();
        let enc = n.encode_action(&[-1.0, 3.0, 1.0, 0.0, 0.0]).unwrap();
        assert_eq!(&enc[..3], &[-1.0, 1.0, 0.0]);
        assert!(
            n.encode_action(&[0.0; 3])
                .unwrap_err()
                .to_string()
                .contains("expected at least 5")
        );
        let short = stats(&[0.0; 2], &[1.0; 2]);
        let err = Normalizer::from_stats(&e, Some(&short), Some(&short), None)
            .unwrap_err()
            .to_string();
        assert!(err.contains("spans dims"), "{err}");
    }
}
