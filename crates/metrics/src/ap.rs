//! Average precision as the official implementation computes it (METRICS.md section 2).

/// One candidate prediction: its confidence and whether it counts as a true positive.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sample {
    pub confidence: f32,
    pub true_positive: bool,
}

/// AP of `samples` against `ground_truths` positives: sort by confidence descending (false
/// positives first on ties), precision and recall per prefix, then the interpolation that walks
/// from the last point to the first keeping the best precision seen. 0 without ground truths.
pub fn average_precision(samples: &[Sample], ground_truths: usize) -> f64 {
    if ground_truths == 0 || samples.is_empty() {
        return 0.0;
    }
    let mut sorted = samples.to_vec();
    sorted.sort_by(|a, b| b.confidence.total_cmp(&a.confidence).then(a.true_positive.cmp(&b.true_positive)));
    let mut points = Vec::with_capacity(sorted.len());
    let mut tp = 0usize;
    for (i, s) in sorted.iter().enumerate() {
        tp += usize::from(s.true_positive);
        points.push((tp as f64 / (i + 1) as f64, tp as f64 / ground_truths as f64));
    }
    let mut best = *points.last().expect("not empty");
    let mut ap = 0.0;
    for &(precision, recall) in points.iter().rev() {
        if precision > best.0 {
            ap += best.0 * (best.1 - recall);
            best = (precision, recall);
        }
    }
    ap + best.1 * best.0
}

#[cfg(test)]
mod tests {
    use super::*;

    fn samples(v: &[(f32, bool)]) -> Vec<Sample> {
        v.iter().map(|&(confidence, true_positive)| Sample { confidence, true_positive }).collect()
    }

    #[test]
    fn the_examples_of_the_metrics_spec() {
        let a = samples(&[(0.3, true), (0.7, true), (0.4, false), (0.8, true), (0.5, false), (0.2, false)]);
        assert!((average_precision(&a, 4) - 0.65).abs() < 1e-9, "{}", average_precision(&a, 4));
        let b = samples(&[(0.8, true), (0.5, false), (0.5, true), (0.5, true), (0.5, false), (0.5, false)]);
        assert!((average_precision(&b, 6) - 1.0 / 3.0).abs() < 1e-9, "{}", average_precision(&b, 6));
    }

    #[test]
    fn empty_and_perfect_cases() {
        assert_eq!(average_precision(&[], 3), 0.0);
        assert_eq!(average_precision(&samples(&[(0.9, true)]), 0), 0.0);
        assert_eq!(average_precision(&samples(&[(0.9, true), (0.8, true)]), 2), 1.0);
        // A false positive above every true one halves the precision of the only point.
        assert_eq!(average_precision(&samples(&[(0.9, false), (0.8, true)]), 1), 0.5);
    }
}
