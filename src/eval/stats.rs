//! Statistics over seeds: means with 95% confidence intervals and paired differences.
//!
//! The interval is Student's t over seeds: `mean +- t(0.975, n-1) * s / sqrt(n)`, with `s` the
//! sample standard deviation (n-1 in the denominator). A paired difference of method A against
//! B is the same interval over the per-seed differences `A_s - B_s` of the runs both have (same
//! setting, order and seed; the test episodes are the same scenes for every method and seed, so
//! the pairs share their test set). One seed gives a mean and no interval.

/// Two-sided 95% quantiles of Student's t, `t(0.975, df)` for df = 1..=30 (to 4 decimals).
const T975: [f64; 30] = [
    12.7062, 4.3027, 3.1824, 2.7764, 2.5706, 2.4469, 2.3646, 2.3060, 2.2622, 2.2281, 2.2010, 2.1788, 2.1604, 2.1448,
    2.1314, 2.1199, 2.1098, 2.1009, 2.0930, 2.0860, 2.0796, 2.0739, 2.0687, 2.0639, 2.0595, 2.0555, 2.0518, 2.0484,
    2.0452, 2.0423,
];

/// `t(0.975, df)`: the table up to 30, then the Cornish-Fisher expansion about the normal
/// quantile (within 1e-4 of the exact value for df > 30).
pub fn t975(df: usize) -> f64 {
    assert!(df >= 1, "t quantile of 0 degrees of freedom");
    if df <= 30 {
        return T975[df - 1];
    }
    let z = 1.959_963_984_540_054_f64;
    let d = df as f64;
    z + (z.powi(3) + z) / (4.0 * d) + (5.0 * z.powi(5) + 16.0 * z.powi(3) + 3.0 * z) / (96.0 * d * d)
}

/// A mean over seeds with its 95% t-interval (`None` with one seed).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    pub mean: f64,
    pub n: usize,
    /// Half the interval's width: the interval is `mean +- half`.
    pub half: Option<f64>,
}

impl Estimate {
    pub fn of(xs: &[f64]) -> Option<Estimate> {
        let n = xs.len();
        if n == 0 || xs.iter().any(|x| !x.is_finite()) {
            return None;
        }
        let mean = xs.iter().sum::<f64>() / n as f64;
        let half = (n > 1).then(|| {
            let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
            t975(n - 1) * (var / n as f64).sqrt()
        });
        Some(Estimate { mean, n, half })
    }

    pub fn lo(&self) -> Option<f64> {
        self.half.map(|h| self.mean - h)
    }

    pub fn hi(&self) -> Option<f64> {
        self.half.map(|h| self.mean + h)
    }

    /// `22.5 ± 4.0` (one decimal), or the mean alone with one seed.
    pub fn show(&self) -> String {
        match self.half {
            Some(h) => format!("{:.1} ± {:.1}", self.mean, h),
            None => format!("{:.1}", self.mean),
        }
    }

    /// `+3.2 [-1.0, 7.4]`: a difference with its interval.
    pub fn show_diff(&self) -> String {
        match (self.lo(), self.hi()) {
            (Some(lo), Some(hi)) => format!("{:+.1} [{:+.1}, {:+.1}]", self.mean, lo, hi),
            _ => format!("{:+.1}", self.mean),
        }
    }

    /// Whether the interval excludes zero (a difference this test calls significant at 5%).
    pub fn excludes_zero(&self) -> bool {
        matches!((self.lo(), self.hi()), (Some(lo), Some(hi)) if lo > 0.0 || hi < 0.0)
    }
}

/// The paired difference `a - b` over the keys both have (e.g. seeds); `None` with no pair.
pub fn paired<K: PartialEq>(a: &[(K, f64)], b: &[(K, f64)]) -> Option<Estimate> {
    let d: Vec<f64> = a.iter().filter_map(|(k, x)| b.iter().find(|(kb, _)| kb == k).map(|(_, y)| x - y)).collect();
    Estimate::of(&d)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// kitchen-joint's three seeds of the README (All 21.6, 24.4, 21.6), by hand:
    /// mean = 67.6 / 3 = 22.5333..., deviations -0.9333, 1.8667, -0.9333,
    /// s^2 = (0.87111 + 3.48444 + 0.87111) / 2 = 2.61333, s / sqrt(3) = sqrt(0.871111) = 0.933333,
    /// half = 4.3027 * 0.933333 = 4.01585, interval [18.5175, 26.5492].
    #[test]
    fn the_t_interval_matches_a_hand_computation() {
        let e = Estimate::of(&[21.6, 24.4, 21.6]).unwrap();
        assert_eq!(e.n, 3);
        assert!((e.mean - 22.533_333_333).abs() < 1e-8);
        assert!((e.half.unwrap() - 4.015_853).abs() < 1e-5, "{:?}", e.half);
        assert!((e.lo().unwrap() - 18.517_480).abs() < 1e-5);
        assert_eq!(e.show(), "22.5 ± 4.0");
        // two values: t(0.975, 1) = 12.7062, s / sqrt(2) = |a - b| / 2
        let e = Estimate::of(&[10.0, 14.0]).unwrap();
        assert!((e.half.unwrap() - 12.7062 * 2.0).abs() < 1e-12);
        // one seed: a mean, no interval
        let e = Estimate::of(&[7.0]).unwrap();
        assert_eq!((e.mean, e.half), (7.0, None));
        assert_eq!(e.show(), "7.0");
        assert!(Estimate::of(&[]).is_none());
        assert!(Estimate::of(&[1.0, f64::NAN]).is_none());
    }

    #[test]
    fn t_quantiles_continue_smoothly_past_the_table() {
        // exact t(0.975, 40) = 2.02108, t(0.975, 120) = 1.97993
        assert!((t975(40) - 2.02108).abs() < 1e-4, "{}", t975(40));
        assert!((t975(120) - 1.97993).abs() < 1e-4, "{}", t975(120));
        assert!(t975(31) < t975(30) && t975(31) > 2.03);
    }

    #[test]
    fn a_method_against_itself_differs_by_exactly_zero() {
        let a = [(0u64, 28.0), (1, 21.6), (2, 30.4)];
        let d = paired(&a, &a).unwrap();
        assert_eq!((d.mean, d.half, d.n), (0.0, Some(0.0), 3));
        assert!(!d.excludes_zero());
        // pairs by key, whatever the order; unpaired keys are left out
        let b = [(2u64, 20.4), (0, 20.0), (7, 99.0)];
        let d = paired(&a, &b).unwrap();
        assert_eq!(d.n, 2);
        assert!((d.mean - 9.0).abs() < 1e-12);
        assert!((d.half.unwrap() - 12.7062 * 1.0).abs() < 1e-9, "differences 8 and 10: s / sqrt 2 = 1");
        assert_eq!(d.show_diff(), "+9.0 [-3.7, +21.7]");
    }
}
