//! Curves across runs: mean and standard deviation at the x values every run shares.

/// One point of a curve aggregated over `n` runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Point {
    pub x: f64,
    pub mean: f64,
    /// Population standard deviation over the runs (numpy's default, ddof = 0); 0 for one run.
    pub std: f64,
    pub n: usize,
}

/// Mean and population standard deviation of `values`; `None` when empty.
pub fn mean_std(values: &[f64]) -> Option<(f64, f64)> {
    if values.is_empty() {
        return None;
    }
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
    Some((mean, var.sqrt()))
}

/// Aggregate one (x, y) curve per run at the x values present in every run (non-finite
/// points already dropped by the caller). A run listing an x twice keeps its last y.
/// One run: its own curve with std 0.
pub fn aggregate(curves: &[Vec<(f64, f64)>]) -> Vec<Point> {
    let Some(first) = curves.first() else {
        return Vec::new();
    };
    let mut xs: Vec<f64> = first.iter().map(|p| p.0).collect();
    xs.sort_by(f64::total_cmp);
    xs.dedup();
    let mut out = Vec::with_capacity(xs.len());
    for x in xs {
        let ys: Option<Vec<f64>> = curves.iter().map(|c| c.iter().rev().find(|p| p.0 == x).map(|p| p.1)).collect();
        if let Some(ys) = ys {
            if let Some((mean, std)) = mean_std(&ys) {
                out.push(Point { x, mean, std, n: ys.len() });
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_and_population_std() {
        let (m, s) = mean_std(&[1.0, 2.0, 3.0, 4.0]).unwrap();
        assert_eq!(m, 2.5);
        assert!((s - 1.25f64.sqrt()).abs() < 1e-12);
        assert_eq!(mean_std(&[]), None);
        assert_eq!(mean_std(&[7.0]), Some((7.0, 0.0)));
    }

    #[test]
    fn aggregates_at_shared_x_only() {
        let a = vec![(1.0, 0.0), (2.0, 1.0), (3.0, 2.0)];
        let b = vec![(2.0, 3.0), (3.0, 4.0), (4.0, 9.0)];
        let agg = aggregate(&[a, b]);
        assert_eq!(agg, vec![Point { x: 2.0, mean: 2.0, std: 1.0, n: 2 }, Point { x: 3.0, mean: 3.0, std: 1.0, n: 2 }]);
        let single = aggregate(&[vec![(5.0, 1.5)]]);
        assert_eq!(single, vec![Point { x: 5.0, mean: 1.5, std: 0.0, n: 1 }]);
        assert!(aggregate(&[]).is_empty());
    }
}
