//! One plot axis as a plotters coordinate: linear or logarithmic, with tick positions chosen
//! here (1-2-5 steps; decades and their multiples on log axes) and tick labels formatted to
//! the precision the ticks need.

use std::ops::Range;

use plotters::coord::ranged1d::{KeyPointHint, NoDefaultFormatting, Ranged, ValueFormatter};

/// Ticks aimed for on a linear axis.
const LINEAR_TICKS: usize = 8;
/// At most this many labelled ticks on a log axis.
const MAX_LOG_TICKS: usize = 8;

/// A finished axis: its range, its scale, and its ticks.
#[derive(Debug, Clone)]
pub(crate) struct Axis {
    lo: f64,
    hi: f64,
    log: bool,
    /// Labelled ticks (bold grid lines).
    major: Vec<f64>,
    /// Unlabelled ticks (light grid lines).
    minor: Vec<f64>,
    /// Decimals of the tick labels, or `None` for scientific notation.
    decimals: Option<usize>,
}

impl Axis {
    /// A linear axis over the data range `[lo, hi]` (finite), padded by `pad` of the span on
    /// each side; `integer`: ticks only at whole numbers (epochs, steps).
    pub(crate) fn linear(lo: f64, hi: f64, pad: f64, integer: bool) -> Self {
        let (mut lo, mut hi) = (lo.min(hi), lo.max(hi));
        if hi - lo <= 1e-12 * lo.abs().max(hi.abs()).max(1e-300) {
            let half = (0.1 * lo.abs()).max(0.5);
            lo -= half;
            hi += half;
        }
        let span = hi - lo;
        let (lo, hi) = (lo - pad * span, hi + pad * span);
        let mut step = nice_step((hi - lo) / LINEAR_TICKS as f64);
        if integer {
            step = step.max(1.0).ceil();
        }
        let major = linear_ticks(lo, hi, step);
        let minor = if integer && (step / 2.0).fract() != 0.0 {
            Vec::new()
        } else {
            linear_ticks(lo, hi, step / 2.0)
        };
        Self::finish(lo, hi, false, major, minor)
    }

    /// A logarithmic axis over the data range `[lo, hi]` (finite, positive), widened by the
    /// factor `(hi / lo)^pad` on each side (at least 5 %).
    /// Bounds are kept within `[1e-150, 1e150]`.
    pub(crate) fn log(lo: f64, hi: f64, pad: f64) -> Self {
        let (lo, hi) = (lo.min(hi).ln(), lo.max(hi).ln());
        let widen = (pad * (hi - lo)).max(1.05f64.ln());
        let lo = (lo - widen).exp().clamp(1e-150, 1e149);
        let hi = (hi + widen).exp().clamp(lo * 1.1, 1e150);
        let (major, minor) = log_ticks(lo, hi);
        Self::finish(lo, hi, true, major, minor)
    }

    fn finish(lo: f64, hi: f64, log: bool, major: Vec<f64>, minor: Vec<f64>) -> Self {
        let decimals = label_decimals(&major);
        Self {
            lo,
            hi,
            log,
            major,
            minor,
            decimals,
        }
    }

    /// The axis range.
    pub(crate) fn bounds(&self) -> (f64, f64) {
        (self.lo, self.hi)
    }

    /// The tick label of `value`.
    /// On a log axis each tick gets the decimals it needs itself (`0.05`, `0.1`, `0.2`); on a
    /// linear axis all ticks share the decimals of the finest one.
    pub(crate) fn label(&self, value: f64) -> String {
        let decimals = match self.decimals {
            Some(_) if self.log => label_decimals(&[value]),
            shared => shared,
        };
        match decimals {
            Some(d) => {
                let s = format!("{value:.d$}");
                // No "-0".
                if s.trim_start_matches('-')
                    .chars()
                    .all(|c| c == '0' || c == '.')
                {
                    s.trim_start_matches('-').to_string()
                } else {
                    s
                }
            }
            None => scientific(value),
        }
    }

    /// The labels of the labelled ticks.
    pub(crate) fn labels(&self) -> Vec<String> {
        self.major.iter().map(|&v| self.label(v)).collect()
    }
}

impl Ranged for Axis {
    type FormatOption = NoDefaultFormatting;
    type ValueType = f64;

    fn map(&self, value: &f64, limit: (i32, i32)) -> i32 {
        let t = if self.log {
            (value.ln() - self.lo.ln()) / (self.hi.ln() - self.lo.ln())
        } else {
            (value - self.lo) / (self.hi - self.lo)
        };
        let px = f64::from(limit.0) + t * f64::from(limit.1 - limit.0);
        // `as` saturates and maps NaN to 0; keep far-off points far off but representable.
        px.round().clamp(-1e6, 1e6) as i32
    }

    fn key_points<Hint: KeyPointHint>(&self, hint: Hint) -> Vec<f64> {
        if hint.weight().allow_light_points() {
            self.minor.iter().chain(&self.major).copied().collect()
        } else {
            self.major.clone()
        }
    }

    fn range(&self) -> Range<f64> {
        self.lo..self.hi
    }
}

impl ValueFormatter<f64> for Axis {
    fn format_ext(&self, value: &f64) -> String {
        self.label(*value)
    }
}

/// The 1-2-2.5-5 step at or above `raw`.
fn nice_step(raw: f64) -> f64 {
    if !(raw.is_finite() && raw > 0.0) {
        return 1.0;
    }
    let magnitude = 10f64.powf(raw.log10().floor());
    let m = raw / magnitude;
    let nice = if m <= 1.0 + 1e-9 {
        1.0
    } else if m <= 2.0 + 1e-9 {
        2.0
    } else if m <= 2.5 + 1e-9 {
        2.5
    } else if m <= 5.0 + 1e-9 {
        5.0
    } else {
        10.0
    };
    nice * magnitude
}

/// Multiples of `step` in `[lo, hi]`.
fn linear_ticks(lo: f64, hi: f64, step: f64) -> Vec<f64> {
    if !(step.is_finite() && step > 0.0) || (hi - lo) / step > 1000.0 {
        return Vec::new();
    }
    let first = (lo / step - 1e-9).ceil() as i64;
    let last = (hi / step + 1e-9).floor() as i64;
    (first..=last).map(|k| k as f64 * step).collect()
}

/// Labelled and unlabelled ticks of a log axis over `[lo, hi]`: decades where the range spans
/// three or more, else 1-2-5 multiples where there are four, else 1-2-3-5, else every integer
/// multiple of the decade, else (a range narrower than one multiple) linear ticks.
fn log_ticks(lo: f64, hi: f64) -> (Vec<f64>, Vec<f64>) {
    let first = lo.log10().floor() as i32;
    let last = hi.log10().ceil() as i32;
    let inside = |v: &f64| *v >= lo * (1.0 - 1e-9) && *v <= hi * (1.0 + 1e-9);
    let multiples = |mantissas: &[f64]| -> Vec<f64> {
        (first..=last)
            .flat_map(|k| mantissas.iter().map(move |m| m * 10f64.powi(k)))
            .filter(inside)
            .collect()
    };
    let every = multiples(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]);
    let decades = multiples(&[1.0]);
    if decades.len() >= 3 {
        let stride = decades.len().div_ceil(MAX_LOG_TICKS);
        let major: Vec<f64> = decades.iter().copied().step_by(stride).collect();
        let minor = if stride == 1 && decades.len() <= 6 {
            every
        } else {
            decades
        };
        return (major, minor);
    }
    let one_two_five = multiples(&[1.0, 2.0, 5.0]);
    let one_two_three_five = multiples(&[1.0, 2.0, 3.0, 5.0]);
    if one_two_five.len() >= 4 {
        return (one_two_five, every);
    }
    if one_two_three_five.len() >= 3 {
        return (one_two_three_five, every);
    }
    if every.len() >= 3 {
        return (every, Vec::new());
    }
    let step = nice_step((hi - lo) / LINEAR_TICKS as f64);
    (linear_ticks(lo, hi, step), Vec::new())
}

/// Decimals that show every tick exactly (at most 4), or `None` for scientific notation
/// (ticks of 100 000 and more, or needing more than 4 decimals).
fn label_decimals(ticks: &[f64]) -> Option<usize> {
    let largest = ticks.iter().fold(0f64, |m, v| m.max(v.abs()));
    if largest >= 1e5 {
        return None;
    }
    (0..=4).find(|&d| {
        let scale = 10f64.powi(d as i32);
        ticks.iter().all(|v| {
            let scaled = v * scale;
            (scaled - scaled.round()).abs() <= 1e-6 * scaled.abs().max(1.0)
        })
    })
}

/// `value` as `1.5e-6` (at most three significant digits, no trailing zeros; 0 as `0`).
fn scientific(value: f64) -> String {
    if value == 0.0 {
        return "0".to_string();
    }
    let s = format!("{value:.2e}");
    match s.split_once('e') {
        Some((mantissa, exponent)) => {
            let mantissa = if mantissa.contains('.') {
                mantissa.trim_end_matches('0').trim_end_matches('.')
            } else {
                mantissa
            };
            format!("{mantissa}e{exponent}")
        }
        None => s,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linear_ticks_are_round_and_labelled_to_their_precision() {
        let a = Axis::linear(0.0, 1.0, 0.0, false);
        assert_eq!(a.labels(), ["0.0", "0.2", "0.4", "0.6", "0.8", "1.0"]);
        let a = Axis::linear(0.0, 30.0, 0.0, true);
        assert_eq!(a.labels(), ["0", "5", "10", "15", "20", "25", "30"]);
        let b = Axis::linear(1.0, 3.0, 0.02, true);
        assert_eq!(b.labels(), ["1", "2", "3"], "whole epochs only");
        let c = Axis::linear(-0.3, 0.3, 0.0, false);
        assert!(c.labels().contains(&"0.0".to_string()), "{:?}", c.labels());
        let d = Axis::linear(0.0, 2e6, 0.0, false);
        assert_eq!(d.labels()[1], "2.5e5");
    }

    #[test]
    fn a_constant_series_still_gets_a_range() {
        let a = Axis::linear(5.0, 5.0, 0.05, false);
        let (lo, hi) = a.bounds();
        assert!(lo < 5.0 && hi > 5.0);
        assert!(!a.labels().is_empty());
        let l = Axis::log(3.0, 3.0, 0.05);
        let (lo, hi) = l.bounds();
        assert!(lo < 3.0 && hi > 3.0 && lo > 0.0);
        assert!(!l.labels().is_empty());
    }

    #[test]
    fn log_ticks_use_decades_then_1_2_5_then_multiples() {
        let (major, minor) = log_ticks(0.001, 10.0);
        assert_eq!(major, [0.001, 0.01, 0.1, 1.0, 10.0]);
        assert!(minor.len() > major.len());
        let (major, _) = log_ticks(4.0, 60.0);
        assert_eq!(major, [5.0, 10.0, 20.0, 50.0]);
        let (major, _) = log_ticks(5.5, 46.0);
        assert_eq!(major, [10.0, 20.0, 30.0]);
        let (major, _) = log_ticks(2.5, 9.5);
        assert_eq!(major, [3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]);
        let (major, _) = log_ticks(11.0, 19.0);
        assert!(major.len() >= 4 && major.iter().all(|v| (11.0..=19.0).contains(v)));
        let (major, _) = log_ticks(3.4, 5.6);
        assert!(major.len() >= 4, "{major:?}");
        let (major, _) = log_ticks(1e-30, 1e30);
        assert!(major.len() <= MAX_LOG_TICKS);
        let axis = Axis::log(0.002, 0.5, 0.0);
        assert_eq!(axis.label(0.002), "0.002");
        assert_eq!(axis.label(0.2), "0.2", "log ticks carry their own decimals");
        assert_eq!(Axis::log(1e-7, 1e-2, 0.0).label(1e-6), "1e-6");
    }

    #[test]
    fn mapping_handles_odd_values() {
        let a = Axis::log(1.0, 100.0, 0.0);
        let (lo, hi) = a.bounds();
        assert_eq!(a.map(&lo, (0, 100)), 0);
        assert_eq!(a.map(&hi, (0, 100)), 100);
        assert_eq!(a.map(&(lo * hi).sqrt(), (0, 100)), 50);
        let _ = a.map(&f64::NAN, (0, 100));
        let _ = a.map(&0.0, (0, 100));
        let _ = a.map(&f64::INFINITY, (0, 100));
    }
}
