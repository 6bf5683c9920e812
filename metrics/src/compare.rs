//! Paired comparison of two evaluation reports of the same videos (e.g. two checkpoints rolled
//! out from the same held-out episodes with the same seeds): per metric, the mean of the
//! per-video differences A − B with its 95% confidence interval, and how many videos A scores
//! better on. Pairing removes the between-video spread, which dominates the unpaired intervals.

use serde::Serialize;

use crate::eval::EvalReport;
use crate::summary::Summary;

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MetricComparison {
    pub metric: String,
    /// Videos scored in both reports.
    pub videos: u64,
    pub mean_a: f64,
    pub mean_b: f64,
    /// Mean of A − B over the paired videos.
    pub mean_difference: f64,
    /// Half-width of its 95% confidence interval (Student t).
    pub ci95: f64,
    /// Videos where A is better (higher PSNR/SSIM, lower LPIPS/EPE).
    pub a_better: u64,
}

fn higher_is_better(metric: &str) -> bool {
    matches!(metric, "psnr" | "ssim_gaussian" | "ssim_gray_uniform")
}

/// Pairs the reports' per-video rows by video name; metrics missing on either side are left out.
/// Videos whose PSNR is +inf on either side (identical frames) are left out of PSNR.
pub fn compare(a: &EvalReport, b: &EvalReport) -> Vec<MetricComparison> {
    let mut out = Vec::new();
    let names = [
        "psnr",
        "ssim_gaussian",
        "ssim_gray_uniform",
        "lpips_alex",
        "epe_tvl1",
    ];
    for (k, name) in names.iter().enumerate() {
        let (mut sa, mut sb, mut diff, mut better) = (
            Summary::default(),
            Summary::default(),
            Summary::default(),
            0,
        );
        for row_a in &a.per_video {
            let Some(row_b) = b.per_video.iter().find(|r| r.video == row_a.video) else {
                continue;
            };
            let (Some(x), Some(y)) = (row_a.values()[k].1, row_b.values()[k].1) else {
                continue;
            };
            if !(x.is_finite() && y.is_finite()) {
                continue;
            }
            sa.add(x);
            sb.add(y);
            diff.add(x - y);
            if (x > y) == higher_is_better(name) && x != y {
                better += 1;
            }
        }
        if diff.count == 0 {
            continue;
        }
        let d = diff.aggregate();
        out.push(MetricComparison {
            metric: (*name).into(),
            videos: d.count,
            mean_a: sa.aggregate().mean,
            mean_b: sb.aggregate().mean,
            mean_difference: d.mean,
            ci95: d.ci95,
            a_better: better,
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::VideoRow;

    fn report(rows: &[(&str, f64, f64)]) -> EvalReport {
        EvalReport {
            metrics: vec![],
            skip_first: 0,
            videos: rows.len(),
            variants: Default::default(),
            aggregates: Default::default(),
            fvd: None,
            per_video: rows
                .iter()
                .map(|(v, psnr, epe)| VideoRow {
                    video: (*v).into(),
                    frames: 4,
                    psnr: Some(*psnr),
                    psnr_identical_frames: None,
                    ssim_gaussian: None,
                    ssim_gray_uniform: None,
                    lpips_alex: None,
                    epe_tvl1: Some(*epe),
                })
                .collect(),
            shard: None,
            fvd_stats: None,
        }
    }

    #[test]
    fn pairs_by_video_and_counts_wins_in_each_metrics_direction() {
        // Widely spread videos, A better by 1 dB on each: the paired interval is tight.
        let a = report(&[
            ("v0", 11.0, 0.5),
            ("v1", 21.0, 0.3),
            ("v2", 31.0, 0.4),
            ("x", 5.0, 0.1),
        ]);
        let b = report(&[("v2", 30.0, 0.5), ("v0", 10.0, 0.4), ("v1", 20.0, 0.6)]);
        let c = compare(&a, &b);
        assert_eq!(c.len(), 2);
        let psnr = &c[0];
        assert_eq!((psnr.metric.as_str(), psnr.videos), ("psnr", 3));
        assert!((psnr.mean_difference - 1.0).abs() < 1e-12);
        assert!(psnr.ci95.abs() < 1e-9, "{psnr:?}");
        assert_eq!(psnr.a_better, 3);
        assert!((psnr.mean_a - 21.0).abs() < 1e-12);
        // EPE: lower is better; A wins on v1 (0.3 < 0.6) and v2 (0.4 < 0.5).
        let epe = &c[1];
        assert_eq!(epe.a_better, 2);
        assert!((epe.mean_difference - (0.1 - 0.3 - 0.1) / 3.0).abs() < 1e-12);
    }
}
