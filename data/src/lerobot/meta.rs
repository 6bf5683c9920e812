//! The line-delimited metadata files: `meta/episodes.jsonl`, `meta/tasks.jsonl`,
//! `meta/episodes_stats.jsonl` (v2.1), and the whole-dataset `meta/stats.json` (v2.0).

use std::collections::BTreeMap;
use std::path::Path;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::DataError;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMeta {
    pub episode_index: usize,
    #[serde(default)]
    pub tasks: Vec<String>,
    pub length: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskMeta {
    pub task_index: usize,
    pub task: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeStats {
    pub episode_index: usize,
    pub stats: BTreeMap<String, FeatureStats>,
}

/// Per-dimension statistics of one feature. Image features keep LeRobot's `[3, 1, 1]` nesting on
/// disk; here every array is flattened.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FeatureStats {
    pub min: Vec<f64>,
    pub max: Vec<f64>,
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    /// Number of frames the statistics cover (v2.1; absent from v2.0's stats.json).
    pub count: Option<u64>,
    /// v3.0's quantiles by key (`q01`, `q10`, `q50`, `q90`, `q99`), per dimension.
    pub quantiles: BTreeMap<String, Vec<f64>>,
    /// Whether the arrays are stored as `[C, 1, 1]` (image statistics).
    pub image_layout: bool,
}

impl FeatureStats {
    /// Statistics of `rows`, each of the same width, with the population standard deviation
    /// (numpy's default, as LeRobot computes it).
    pub fn of_rows<'a>(rows: impl IntoIterator<Item = &'a [f32]>) -> FeatureStats {
        let mut rows = rows.into_iter().peekable();
        let w = rows.peek().map_or(0, |r| r.len());
        let (mut min, mut max) = (vec![f64::INFINITY; w], vec![f64::NEG_INFINITY; w]);
        let (mut sum, mut sq) = (vec![0.0; w], vec![0.0; w]);
        let mut n = 0u64;
        for row in rows {
            for (i, &v) in row.iter().enumerate().take(w) {
                let v = f64::from(v);
                min[i] = min[i].min(v);
                max[i] = max[i].max(v);
                sum[i] += v;
                sq[i] += v * v;
            }
            n += 1;
        }
        if n == 0 {
            return FeatureStats::default();
        }
        let nf = n as f64;
        let mean: Vec<f64> = sum.iter().map(|s| s / nf).collect();
        let std = sq
            .iter()
            .zip(&mean)
            .map(|(s, m)| (s / nf - m * m).max(0.0).sqrt())
            .collect();
        FeatureStats {
            min,
            max,
            mean,
            std,
            count: Some(n),
            quantiles: BTreeMap::new(),
            image_layout: false,
        }
    }

    /// Adds LeRobot v3.0's quantiles of `rows`, exact (numpy's linear interpolation between
    /// order statistics; LeRobot itself estimates them from histograms).
    pub fn with_quantiles<'a>(mut self, rows: impl IntoIterator<Item = &'a [f32]>) -> FeatureStats {
        let rows: Vec<&[f32]> = rows.into_iter().collect();
        let w = self.mean.len();
        let mut columns: Vec<Vec<f64>> = (0..w)
            .map(|i| rows.iter().map(|r| f64::from(r[i])).collect())
            .collect();
        for c in &mut columns {
            c.sort_by(f64::total_cmp);
        }
        for (key, q) in QUANTILES {
            let values = columns
                .iter()
                .map(|c| sorted_quantile(c.len(), q, |k| c[k]))
                .collect();
            self.quantiles.insert(key.to_string(), values);
        }
        self
    }

    /// Combines per-episode statistics the way LeRobot's `aggregate_stats` does: count-weighted
    /// means, variances from the law of total variance, element-wise min and max.
    pub fn aggregate(parts: &[&FeatureStats]) -> Option<FeatureStats> {
        let first = parts.first()?;
        let w = first.mean.len();
        let total: f64 = parts.iter().map(|p| p.count.unwrap_or(1) as f64).sum();
        let mut mean = vec![0.0; w];
        for p in parts {
            let c = p.count.unwrap_or(1) as f64;
            for (m, v) in mean.iter_mut().zip(&p.mean) {
                *m += v * c / total;
            }
        }
        let mut var = vec![0.0; w];
        for p in parts {
            let c = p.count.unwrap_or(1) as f64;
            for i in 0..w {
                let d = p.mean[i] - mean[i];
                var[i] += (p.std[i] * p.std[i] + d * d) * c / total;
            }
        }
        let fold = |init: f64, pick: fn(&FeatureStats) -> &Vec<f64>, f: fn(f64, f64) -> f64| {
            (0..w)
                .map(|i| parts.iter().map(|p| pick(p)[i]).fold(init, f))
                .collect::<Vec<f64>>()
        };
        // Quantiles do not compose; LeRobot takes their count-weighted mean, and so does this.
        let quantiles = first
            .quantiles
            .keys()
            .filter(|k| parts.iter().all(|p| p.quantiles.contains_key(*k)))
            .map(|k| {
                let mut v = vec![0.0; w];
                for p in parts {
                    let c = p.count.unwrap_or(1) as f64;
                    for (acc, x) in v.iter_mut().zip(&p.quantiles[k]) {
                        *acc += x * c / total;
                    }
                }
                (k.clone(), v)
            })
            .collect();
        Some(FeatureStats {
            min: fold(f64::INFINITY, |p| &p.min, f64::min),
            max: fold(f64::NEG_INFINITY, |p| &p.max, f64::max),
            mean,
            std: var.into_iter().map(f64::sqrt).collect(),
            count: Some(total as u64),
            quantiles,
            image_layout: first.image_layout,
        })
    }
}

/// LeRobot v3.0's quantile keys and levels.
pub const QUANTILES: [(&str, f64); 5] = [
    ("q01", 0.01),
    ("q10", 0.10),
    ("q50", 0.50),
    ("q90", 0.90),
    ("q99", 0.99),
];

/// The `q` quantile of `n` sorted values read through `at`, by linear interpolation between the
/// order statistics at `q·(n − 1)` (numpy's default).
pub fn sorted_quantile(n: usize, q: f64, at: impl Fn(usize) -> f64) -> f64 {
    if n == 0 {
        return 0.0;
    }
    let pos = q * (n - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    at(lo) + (at(hi) - at(lo)) * (pos - lo as f64)
}

fn flatten(value: &serde_json::Value, out: &mut Vec<f64>) -> Result<(), String> {
    match value {
        serde_json::Value::Number(n) => {
            out.push(n.as_f64().ok_or("number out of range")?);
            Ok(())
        }
        serde_json::Value::Array(items) => items.iter().try_for_each(|item| flatten(item, out)),
        other => Err(format!("expected numbers, found {other}")),
    }
}

impl<'de> Deserialize<'de> for FeatureStats {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        use serde::de::Error;
        let map = BTreeMap::<String, serde_json::Value>::deserialize(d)?;
        let mut stats = FeatureStats::default();
        for (key, value) in &map {
            let mut flat = Vec::new();
            flatten(value, &mut flat).map_err(|e| D::Error::custom(format!("`{key}`: {e}")))?;
            match key.as_str() {
                "min" => stats.min = flat,
                "max" => stats.max = flat,
                "mean" => {
                    stats.image_layout = value
                        .as_array()
                        .and_then(|a| a.first())
                        .is_some_and(|v| v.is_array());
                    stats.mean = flat
                }
                "std" => stats.std = flat,
                "count" => stats.count = flat.first().map(|&c| c as u64),
                q if q.len() == 3
                    && q.starts_with('q')
                    && q[1..].bytes().all(|b| b.is_ascii_digit()) =>
                {
                    stats.quantiles.insert(q.to_string(), flat);
                }
                _ => {} // other extras are not used here
            }
        }
        let w = stats.mean.len();
        for (name, v) in [
            ("min", &stats.min),
            ("max", &stats.max),
            ("std", &stats.std),
        ] {
            if v.len() != w {
                return Err(D::Error::custom(format!(
                    "`{name}` has {} values, `mean` has {w}",
                    v.len()
                )));
            }
        }
        Ok(stats)
    }
}

impl Serialize for FeatureStats {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeMap;
        let shape = |v: &[f64]| -> serde_json::Value {
            if self.image_layout {
                serde_json::json!(v.iter().map(|x| [[x]]).collect::<Vec<_>>())
            } else {
                serde_json::json!(v)
            }
        };
        let mut map = s.serialize_map(None)?;
        map.serialize_entry("min", &shape(&self.min))?;
        map.serialize_entry("max", &shape(&self.max))?;
        map.serialize_entry("mean", &shape(&self.mean))?;
        map.serialize_entry("std", &shape(&self.std))?;
        if let Some(c) = self.count {
            map.serialize_entry("count", &[c])?;
        }
        for (key, values) in &self.quantiles {
            map.serialize_entry(key, &shape(values))?;
        }
        map.end()
    }
}

/// Reads a JSON-lines file; errors name the line.
pub fn read_jsonl<T: DeserializeOwned>(path: &Path) -> Result<Vec<T>, DataError> {
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| serde_json::from_str(l).map_err(|e| DataError::json(path, Some(i + 1), e)))
        .collect()
}

pub fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T, DataError> {
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| DataError::json(path, None, e))
}

pub fn jsonl_string<T: Serialize>(rows: &[T]) -> String {
    let mut out = String::new();
    for row in rows {
        // Serialising plain data structs cannot fail.
        out.push_str(&serde_json::to_string(row).unwrap_or_default());
        out.push('\n');
    }
    out
}

/// GR00T-style `meta/modality.json`: named slices of `observation.state` and `action`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Modality {
    #[serde(default)]
    pub state: BTreeMap<String, Slice>,
    #[serde(default)]
    pub action: BTreeMap<String, Slice>,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Slice {
    pub start: usize,
    pub end: usize,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_parse_vectors_and_images() {
        let s: FeatureStats = serde_json::from_str(
            r#"{"min":[0,1],"max":[2,3],"mean":[1,2],"std":[0.5,0.5],"count":[10]}"#,
        )
        .unwrap();
        assert_eq!(s.count, Some(10));
        assert!(!s.image_layout);
        let img: FeatureStats = serde_json::from_str(
            r#"{"min":[[[0]],[[0]],[[0]]],"max":[[[1]],[[1]],[[1]]],"mean":[[[0.5]],[[0.4]],[[0.3]]],"std":[[[0.1]],[[0.1]],[[0.1]]]}"#,
        )
        .unwrap();
        assert!(img.image_layout);
        assert_eq!(img.mean, vec![0.5, 0.4, 0.3]);
        let back: FeatureStats =
            serde_json::from_str(&serde_json::to_string(&img).unwrap()).unwrap();
        assert_eq!(back, img);
        let bad = serde_json::from_str::<FeatureStats>(
            r#"{"min":[0],"max":[1,2],"mean":[1,2],"std":[1,1]}"#,
        );
        assert!(bad.unwrap_err().to_string().contains("`min` has 1 values"));
    }

    #[test]
    fn aggregate_equals_stats_of_the_union() {
        let a: Vec<[f32; 2]> = vec![[0.0, 1.0], [1.0, 3.0], [5.0, -1.0]];
        let b: Vec<[f32; 2]> = vec![[2.0, 2.0], [-4.0, 0.5]];
        let sa = FeatureStats::of_rows(a.iter().map(|r| &r[..]));
        let sb = FeatureStats::of_rows(b.iter().map(|r| &r[..]));
        let all = FeatureStats::of_rows(a.iter().chain(&b).map(|r| &r[..]));
        let agg = FeatureStats::aggregate(&[&sa, &sb]).unwrap();
        assert_eq!(agg.count, Some(5));
        assert_eq!(
            (agg.min.clone(), agg.max.clone()),
            (all.min.clone(), all.max.clone())
        );
        for i in 0..2 {
            assert!((agg.mean[i] - all.mean[i]).abs() < 1e-12);
            assert!((agg.std[i] - all.std[i]).abs() < 1e-12);
        }
    }
}
