//! VOC all-point average precision, computed as the published numpy code
//! computes it, down to the float32 recalls and numpy's pairwise summation,
//! so that the same matches give bit-identical AP.

/// Average precision of score-ranked predictions: `matched[k]` says whether
/// the k-th best-scored prediction found a ground-truth object; `n_gt` is
/// the number of ground-truth objects. `n_gt = 0` with no predictions gives
/// 0, as published; callers decide what a class without ground truth means.
///
/// Published steps: precision_k = TP_k / k; recall_k = TP_k / n_gt in
/// float32; pad precision with 0 on both ends and recall with 0 and 1; make
/// precision non-increasing from the right; sum (r_i − r_{i−1}) · p_i over
/// the indices where recall changes, with numpy's pairwise sum.
pub fn average_precision(matched: &[bool], n_gt: usize, terms: &mut Vec<f64>) -> f64 {
    let n = matched.len();
    // precision[0..=n+1] and recall[0..=n+1], padded.
    let mut precision = Vec::with_capacity(n + 2);
    let mut recall = Vec::with_capacity(n + 2);
    precision.push(0.0);
    recall.push(0.0);
    let mut tp = 0u32;
    for (k, &m) in matched.iter().enumerate() {
        tp += m as u32;
        precision.push(tp as f64 / (k + 1) as f64);
        recall.push((tp as f32 / n_gt as f32) as f64);
    }
    precision.push(0.0);
    recall.push(1.0);
    for i in (0..precision.len() - 1).rev() {
        precision[i] = np_maximum(precision[i], precision[i + 1]);
    }
    terms.clear();
    for i in 1..recall.len() {
        if recall[i] != recall[i - 1] {
            terms.push((recall[i] - recall[i - 1]) * precision[i]);
        }
    }
    pairwise_sum(terms)
}

/// `np.maximum`: NaN wins.
fn np_maximum(a: f64, b: f64) -> f64 {
    if a.is_nan() || b.is_nan() {
        f64::NAN
    } else {
        a.max(b)
    }
}

/// numpy's pairwise summation of a contiguous float64 array (`np.sum`):
/// plain loop below 8 elements, eight interleaved partial sums up to 128,
/// halves (rounded down to a multiple of 8) above.
pub fn pairwise_sum(a: &[f64]) -> f64 {
    let n = a.len();
    if n < 8 {
        let mut res = 0.0;
        for &v in a {
            res += v;
        }
        res
    } else if n <= 128 {
        let mut r = [0.0; 8];
        r.copy_from_slice(&a[..8]);
        let mut i = 8;
        while i < n - n % 8 {
            for j in 0..8 {
                r[j] += a[i + j];
            }
            i += 8;
        }
        let mut res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for &v in &a[i..] {
            res += v;
        }
        res
    } else {
        let mut n2 = n / 2;
        n2 -= n2 % 8;
        pairwise_sum(&a[..n2]) + pairwise_sum(&a[n2..])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ap(matched: &[bool], n_gt: usize) -> f64 {
        average_precision(matched, n_gt, &mut Vec::new())
    }

    #[test]
    fn hand_computed_precision_recall_sequences() {
        // Ranked TP, FP, TP with 2 ground truth: precision 1, ½, ⅔; recall
        // ½, ½, 1. Monotone precision: 1, ⅔, ⅔. AP = ½·1 + ½·⅔ = ⅚.
        assert!((ap(&[true, false, true], 2) - 5.0 / 6.0).abs() < 1e-12);
        // All correct, all found: AP 1.
        assert_eq!(ap(&[true, true, true], 3), 1.0);
        // FP first, then both found: precision ½, ⅔ → AP = ½·⅔ + ½·⅔ = ⅔.
        assert!((ap(&[false, true, true], 2) - 2.0 / 3.0).abs() < 1e-12);
        // Half the ground truth never found: AP = ½.
        assert_eq!(ap(&[true], 2), 0.5);
        // Nothing matched, or nothing predicted: 0.
        assert_eq!(ap(&[false, false], 4), 0.0);
        assert_eq!(ap(&[], 4), 0.0);
        assert_eq!(ap(&[], 0), 0.0);
    }

    #[test]
    fn recall_is_rounded_to_float32() {
        // One TP out of 3 ground truth: recall is float32(1/3), not 1/3.
        let v = ap(&[true], 3);
        assert_eq!(v, (1.0f32 / 3.0f32) as f64);
        assert_ne!(v, 1.0 / 3.0);
    }

    #[test]
    fn pairwise_sum_follows_numpy_blocking() {
        // Below 8: left to right.
        let a = [1e16, 1.0, -1e16, 1.0];
        assert_eq!(pairwise_sum(&a), ((1e16 + 1.0) - 1e16) + 1.0);
        // 8 to 128: eight lanes, then a fixed tree, then the tail.
        let b: Vec<f64> = (0..21).map(|i| 1.0 / (i as f64 + 1.0)).collect();
        let mut r = [0.0; 8];
        for (i, v) in b[..16].iter().enumerate() {
            r[i % 8] += v;
        }
        let mut expected = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for v in &b[16..] {
            expected += v;
        }
        assert_eq!(pairwise_sum(&b), expected);
        // Above 128: split at a multiple of 8.
        let c: Vec<f64> = (0..300).map(|i| (i as f64).sin()).collect();
        assert_eq!(
            pairwise_sum(&c),
            pairwise_sum(&c[..144]) + pairwise_sum(&c[144..])
        );
    }
}
