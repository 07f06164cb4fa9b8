//! Small order statistics, one definition each, for every stage that summarizes samples
//! (bench latencies, drift errors, ROS heartbeats, dataset ranges).

/// Nearest-rank quantile `q` (0..=1) of sorted `values`: the smallest value with at least a
/// fraction `q` of the values at or below it. `T::default()` when there are none.
pub fn nearest_rank<T: Copy + Default>(sorted: &[T], q: f64) -> T {
    if sorted.is_empty() {
        return T::default();
    }
    let k = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    sorted[k - 1]
}

/// Median of `values` in any order (mean of the middle two for an even count); NaN for none.
pub fn median(values: &[f64]) -> f64 {
    let mut s = values.to_vec();
    s.sort_by(f64::total_cmp);
    match s.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => s[n / 2],
        n => (s[n / 2 - 1] + s[n / 2]) / 2.0,
    }
}

/// Quantile `q` of sorted, non-empty `values` with linear interpolation (numpy's default).
pub fn linear_quantile(sorted: &[f32], q: f64) -> f32 {
    let h = (sorted.len() - 1) as f64 * q;
    let lo = h.floor() as usize;
    let hi = (lo + 1).min(sorted.len() - 1);
    let (a, b) = (sorted[lo] as f64, sorted[hi] as f64);
    (a + (h - lo as f64) * (b - a)) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_takes_the_smallest_value_covering_q() {
        let v: Vec<f64> = (1..=10).map(f64::from).collect();
        assert_eq!(nearest_rank(&v, 0.5), 5.0);
        assert_eq!(nearest_rank(&v, 0.95), 10.0);
        assert_eq!(nearest_rank(&v, 0.91), 10.0);
        assert_eq!(nearest_rank(&v, 0.9), 9.0);
        assert_eq!(nearest_rank(&v, 0.0), 1.0);
        assert_eq!(nearest_rank(&v, 1.0), 10.0);
        assert_eq!(nearest_rank::<f64>(&[], 0.5), 0.0);
    }

    #[test]
    fn median_of_odd_and_even_counts() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), 2.5);
        assert!(median(&[]).is_nan());
    }

    #[test]
    fn linear_quantile_matches_numpy() {
        // numpy.quantile([1, 2, 3, 4], [0.01, 0.5, 0.99]) = [1.03, 2.5, 3.97]
        let v = [1.0f32, 2.0, 3.0, 4.0];
        assert!((linear_quantile(&v, 0.01) - 1.03).abs() < 1e-6);
        assert_eq!(linear_quantile(&v, 0.5), 2.5);
        assert!((linear_quantile(&v, 0.99) - 3.97).abs() < 1e-6);
        assert_eq!(linear_quantile(&[5.0], 0.99), 5.0);
    }
}
