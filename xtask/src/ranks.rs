//! How well each label-free evidence signal of `adacrop adapt` ranks the true per-keypoint
//! error: over every adaptation step of a set of runs (each step against the step it started
//! from), the Spearman rank correlation between the signal's change and the true mean-L1
//! change, and how often the two move the same way.

use std::fmt::Write as _;

use adacrop_train::adapt::{AdaptReport, Evidence};

/// Keypoint names in channel order.
const KEYPOINTS: [&str; 3] = ["VP", "left", "right"];

/// A label-free signal and the keypoints it speaks for.
struct Signal {
    name: &'static str,
    keypoints: &'static [usize],
    value: fn(&Evidence, usize) -> Option<f64>,
}

const SIGNALS: [Signal; 6] = [
    Signal {
        name: "score (the keep rule's)",
        keypoints: &[0, 1, 2],
        value: |e, k| Some(e.score()[k]),
    },
    Signal {
        name: "VP stereo disparity",
        keypoints: &[0],
        value: |e, _| e.vp_disparity_px,
    },
    Signal {
        name: "flip consistency",
        keypoints: &[0, 1, 2],
        value: |e, k| Some(e.flip_px[k]),
    },
    Signal {
        name: "intercept disparity",
        keypoints: &[1, 2],
        value: |e, k| e.intercept_disparity_px.map(|d| d[k - 1]),
    },
    Signal {
        name: "base width",
        keypoints: &[1, 2],
        value: |e, _| Some(e.base_width_px),
    },
    Signal {
        name: "canonical base width",
        keypoints: &[1, 2],
        value: |e, _| e.canonical_base_width_px,
    },
];

/// One step of a run against the step it started from: evidence and true mean L1 of both.
#[derive(Debug, Clone)]
pub struct StepChange {
    /// Evidence of the predecessor and of the step.
    pub evidence: [Evidence; 2],
    /// The prior fit's median misfit (the earlier selection criterion) of both, px.
    pub prior_fit: [Option<f64>; 2],
    /// True mean L1 per keypoint of both, px.
    pub truth: [[f64; 3]; 2],
}

/// Every step of `report` that has evidence and an evaluation, with its predecessor: the one a
/// judged step was compared with (`decisions`), else the previous evaluated step.
pub fn step_changes(report: &AdaptReport) -> Vec<StepChange> {
    let evidence = |step: &str| {
        report
            .evidence
            .iter()
            .find(|e| e.step == step)
            .map(|e| e.evidence)
    };
    let fit = |step: &str| {
        report
            .prior_fit
            .iter()
            .find(|f| f.step == step)
            .and_then(|f| f.median_px)
    };
    let mut out = Vec::new();
    for (i, point) in report.eval.iter().enumerate().skip(1) {
        let predecessor = report
            .decisions
            .iter()
            .find(|d| d.step == point.after)
            .map(|d| d.predecessor.clone())
            .unwrap_or_else(|| report.eval[i - 1].after.clone());
        let Some(before_eval) = report.eval.iter().find(|e| e.after == predecessor) else {
            continue;
        };
        if let (Some(b), Some(a)) = (evidence(&predecessor), evidence(&point.after)) {
            out.push(StepChange {
                evidence: [b, a],
                prior_fit: [fit(&predecessor), fit(&point.after)],
                truth: [before_eval.mean_l1_px, point.mean_l1_px],
            });
        }
    }
    out
}

/// `log(after / before)` with both floored at `floor` (a signal at 0 px stays comparable).
fn log_ratio(before: f64, after: f64, floor: f64) -> Option<f64> {
    let r = (after.max(floor) / before.max(floor)).ln();
    r.is_finite().then_some(r)
}

/// Average ranks (ties share the mean of their ranks), 1-based.
fn ranks(values: &[f64]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..values.len()).collect();
    order.sort_by(|&a, &b| values[a].total_cmp(&values[b]));
    let mut out = vec![0.0; values.len()];
    let mut i = 0;
    while i < order.len() {
        let mut j = i;
        while j + 1 < order.len() && values[order[j + 1]] == values[order[i]] {
            j += 1;
        }
        let rank = (i + j) as f64 / 2.0 + 1.0;
        for &o in &order[i..=j] {
            out[o] = rank;
        }
        i = j + 1;
    }
    out
}

/// Spearman's rank correlation of `x` and `y` (Pearson's of their average ranks); `None` for
/// fewer than 3 pairs or a constant series.
pub fn spearman(x: &[f64], y: &[f64]) -> Option<f64> {
    if x.len() != y.len() || x.len() < 3 {
        return None;
    }
    let (rx, ry) = (ranks(x), ranks(y));
    let n = rx.len() as f64;
    let (mx, my) = (rx.iter().sum::<f64>() / n, ry.iter().sum::<f64>() / n);
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (a, b) in rx.iter().zip(&ry) {
        sxy += (a - mx) * (b - my);
        sxx += (a - mx) * (a - mx);
        syy += (b - my) * (b - my);
    }
    (sxx > 0.0 && syy > 0.0).then(|| sxy / (sxx * syy).sqrt())
}

/// One row of the table: a signal's rank correlation and sign agreement per keypoint.
#[derive(Debug, Clone, PartialEq)]
pub struct SignalRank {
    /// The signal.
    pub signal: String,
    /// Per keypoint (VP, left, right): `(spearman, fraction of steps moving the same way, steps)`
    /// or `None` where the signal does not speak for the keypoint.
    pub per_keypoint: [Option<(Option<f64>, f64, usize)>; 3],
}

/// Rank every signal (and the prior fit's median misfit) over `changes`.
pub fn rank_signals(changes: &[StepChange]) -> Vec<SignalRank> {
    let measure = |pairs: Vec<(f64, f64)>| {
        let n = pairs.len();
        let (x, y): (Vec<f64>, Vec<f64>) = pairs.into_iter().unzip();
        let agree = x
            .iter()
            .zip(&y)
            .filter(|(a, b)| a.signum() == b.signum())
            .count();
        (spearman(&x, &y), agree as f64 / n.max(1) as f64, n)
    };
    let truth = |c: &StepChange, k: usize| log_ratio(c.truth[0][k], c.truth[1][k], 0.5);
    let mut rows: Vec<SignalRank> = SIGNALS
        .iter()
        .map(|s| {
            let mut per = [None, None, None];
            for &k in s.keypoints {
                let pairs = changes
                    .iter()
                    .filter_map(|c| {
                        let b = (s.value)(&c.evidence[0], k)?;
                        let a = (s.value)(&c.evidence[1], k)?;
                        Some((log_ratio(b, a, 1.0)?, truth(c, k)?))
                    })
                    .collect();
                per[k] = Some(measure(pairs));
            }
            SignalRank {
                signal: s.name.to_string(),
                per_keypoint: per,
            }
        })
        .collect();
    let mut per = [None, None, None];
    for (k, slot) in per.iter_mut().enumerate() {
        let pairs = changes
            .iter()
            .filter_map(|c| {
                let (b, a) = (c.prior_fit[0]?, c.prior_fit[1]?);
                Some((log_ratio(b, a, 1.0)?, truth(c, k)?))
            })
            .collect();
        *slot = Some(measure(pairs));
    }
    rows.push(SignalRank {
        signal: "prior fit median (earlier criterion)".to_string(),
        per_keypoint: per,
    });
    rows
}

/// The ranking as a markdown table.
pub fn markdown(rows: &[SignalRank]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "| signal | {} |\n|---|---|---|---|",
        KEYPOINTS
            .iter()
            .map(|k| format!("{k}: rho / same sign / steps"))
            .collect::<Vec<_>>()
            .join(" | ")
    );
    for r in rows {
        let cells: Vec<String> = r
            .per_keypoint
            .iter()
            .map(|c| match c {
                None => "—".to_string(),
                Some((rho, agree, n)) => format!(
                    "{} / {:.0} % / {n}",
                    rho.map_or("—".to_string(), |r| format!("{r:+.2}")),
                    100.0 * agree
                ),
            })
            .collect();
        let _ = writeln!(s, "| {} | {} |", r.signal, cells.join(" | "));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spearman_of_known_series() {
        let x = [1.0, 2.0, 3.0, 4.0, 5.0];
        assert_eq!(spearman(&x, &[2.0, 4.0, 6.0, 8.0, 100.0]), Some(1.0));
        assert_eq!(spearman(&x, &[5.0, 4.0, 3.0, 2.0, 1.0]), Some(-1.0));
        // Ties share their mean rank: ranks of y are 1.5, 1.5, 3, 4, 5.
        let rho = spearman(&x, &[1.0, 1.0, 3.0, 4.0, 5.0]).unwrap_or(f64::NAN);
        assert!((rho - 0.9746794344808963).abs() < 1e-12, "{rho}");
        assert_eq!(spearman(&x, &[1.0; 5]), None);
        assert_eq!(spearman(&x[..2], &x[..2]), None);
    }

    fn evidence(score: [f64; 3]) -> Evidence {
        Evidence {
            vp_disparity_px: Some(score[0]),
            flip_px: [0.0; 3],
            intercept_disparity_px: Some([0.0; 2]),
            base_width_px: score[1],
            canonical_base_width_px: Some(0.0),
        }
    }

    #[test]
    fn a_signal_that_follows_the_truth_ranks_at_one() {
        // Four steps: the score of each keypoint moves exactly as its true error.
        let changes: Vec<StepChange> = [0.5, 0.8, 1.2, 2.0]
            .iter()
            .map(|&f| StepChange {
                evidence: [evidence([10.0; 3]), evidence([10.0 * f; 3])],
                prior_fit: [Some(100.0), Some(100.0 / f)],
                truth: [[20.0; 3], [20.0 * f; 3]],
            })
            .collect();
        let rows = rank_signals(&changes);
        let score = &rows[0];
        for k in 0..3 {
            let (rho, agree, n) = score.per_keypoint[k].unwrap_or((None, 0.0, 0));
            assert_eq!(rho, Some(1.0));
            assert_eq!(n, 4);
            assert_eq!(agree, 1.0);
        }
        // The prior fit moved the other way.
        let fit = rows.last().and_then(|r| r.per_keypoint[0]);
        assert_eq!(fit.and_then(|f| f.0), Some(-1.0));
        // The intercept disparity never changed: no correlation.
        assert_eq!(rows[3].per_keypoint[1].and_then(|f| f.0), None);
        assert!(markdown(&rows).contains("| score (the keep rule's) | +1.00 / "));
    }
}
