//! Threshold-free ranking metrics for event detection: average precision (the
//! step-wise AUPRC, no interpolation) and ROC-AUC (Mann-Whitney, ties count 1/2).
//! How an event's score is formed (e.g. max risk in a window) is the caller's choice.

use serde::{Deserialize, Serialize};

use crate::StatsError;

/// One scored unit: an injected deviation (positive) or a control (negative).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ScoredEvent {
    /// Detector score; larger means more likely an event.
    pub score: f64,
    /// Whether the unit is a true event.
    pub positive: bool,
}

fn check(scores: &[f64], labels: &[bool]) -> Result<(), StatsError> {
    if scores.len() != labels.len() {
        return Err(StatsError::LengthMismatch {
            left: scores.len(),
            right: labels.len(),
        });
    }
    if scores.is_empty() {
        return Err(StatsError::Empty("ranking metric without scores"));
    }
    if let Some(i) = scores.iter().position(|s| s.is_nan()) {
        return Err(StatsError::NonFinite(i));
    }
    Ok(())
}

/// Average precision AP = Σ_j (R_j − R_{j−1}) P_j over the distinct score
/// thresholds in decreasing order (tied scores form one threshold), with P_j, R_j
/// the precision and recall of "score ≥ threshold j". Equals scikit-learn's
/// `average_precision_score`. ±∞ scores are allowed; NaN is an error; no positives
/// is `Undefined`.
pub fn average_precision(scores: &[f64], labels: &[bool]) -> Result<f64, StatsError> {
    check(scores, labels)?;
    let n_pos = labels.iter().filter(|&&l| l).count();
    if n_pos == 0 {
        return Err(StatsError::Undefined("average precision without positives"));
    }
    let mut idx: Vec<usize> = (0..scores.len()).collect();
    idx.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
    let (mut tp, mut fp, mut ap, mut prev_recall) = (0usize, 0usize, 0.0, 0.0);
    let mut i = 0;
    while i < idx.len() {
        let s = scores[idx[i]];
        while i < idx.len() && scores[idx[i]] == s {
            if labels[idx[i]] {
                tp += 1;
            } else {
                fp += 1;
            }
            i += 1;
        }
        let recall = tp as f64 / n_pos as f64;
        let precision = tp as f64 / (tp + fp) as f64;
        ap += (recall - prev_recall) * precision;
        prev_recall = recall;
    }
    Ok(ap)
}

/// ROC-AUC = P(score⁺ > score⁻) + ½ P(score⁺ = score⁻), by ranks (O(n log n)).
/// Needs at least one positive and one negative (`Undefined` otherwise).
pub fn roc_auc(scores: &[f64], labels: &[bool]) -> Result<f64, StatsError> {
    check(scores, labels)?;
    let n_pos = labels.iter().filter(|&&l| l).count();
    let n_neg = labels.len() - n_pos;
    if n_pos == 0 || n_neg == 0 {
        return Err(StatsError::Undefined(
            "ROC-AUC needs positives and negatives",
        ));
    }
    let mut idx: Vec<usize> = (0..scores.len()).collect();
    idx.sort_by(|&a, &b| scores[a].total_cmp(&scores[b]));
    // sum of mid-ranks (1-based) of the positives
    let mut rank_sum = 0.0;
    let mut i = 0;
    while i < idx.len() {
        let mut j = i;
        while j < idx.len() && scores[idx[j]] == scores[idx[i]] {
            j += 1;
        }
        let mid_rank = (i + 1 + j) as f64 / 2.0;
        rank_sum += mid_rank * idx[i..j].iter().filter(|&&k| labels[k]).count() as f64;
        i = j;
    }
    let u = rank_sum - (n_pos * (n_pos + 1)) as f64 / 2.0;
    Ok(u / (n_pos as f64 * n_neg as f64))
}

fn split(events: &[ScoredEvent]) -> (Vec<f64>, Vec<bool>) {
    events.iter().map(|e| (e.score, e.positive)).unzip()
}

/// Event AUPRC (each injected deviation is one event): [`average_precision`] of the records.
pub fn event_auprc(events: &[ScoredEvent]) -> Result<f64, StatsError> {
    let (s, l) = split(events);
    average_precision(&s, &l)
}

/// Event ROC-AUC: [`roc_auc`] of the records.
pub fn event_roc_auc(events: &[ScoredEvent]) -> Result<f64, StatsError> {
    let (s, l) = split(events);
    roc_auc(&s, &l)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn average_precision_matches_the_scikit_learn_example() {
        let ap = average_precision(&[0.1, 0.4, 0.35, 0.8], &[false, false, true, true]).unwrap();
        assert!((ap - 0.833_333_333_333_333_4).abs() < 1e-12);
        let auc = roc_auc(&[0.1, 0.4, 0.35, 0.8], &[false, false, true, true]).unwrap();
        assert!((auc - 0.75).abs() < 1e-12);
    }

    #[test]
    fn ties_are_one_threshold() {
        // all tied: AP = prevalence, AUC = 1/2
        let ap = average_precision(&[0.5; 4], &[true, false, false, false]).unwrap();
        assert!((ap - 0.25).abs() < 1e-12);
        assert!((roc_auc(&[0.5; 4], &[true, false, false, false]).unwrap() - 0.5).abs() < 1e-12);
    }

    #[test]
    fn perfect_ranking_scores_one_and_reversed_ranking_scores_zero_auc() {
        let s = [0.9, 0.8, 0.2, 0.1];
        let l = [true, true, false, false];
        assert_eq!(average_precision(&s, &l).unwrap(), 1.0);
        assert_eq!(roc_auc(&s, &l).unwrap(), 1.0);
        let r = [false, false, true, true];
        assert_eq!(roc_auc(&s, &r).unwrap(), 0.0);
        let events: Vec<ScoredEvent> = s
            .iter()
            .zip(l)
            .map(|(&score, positive)| ScoredEvent { score, positive })
            .collect();
        assert_eq!(event_auprc(&events).unwrap(), 1.0);
    }

    #[test]
    fn rank_metrics_agree_with_brute_force_definitions_on_random_tied_data() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for _ in 0..200 {
            let n = rng.gen_range(2..60);
            let scores: Vec<f64> = (0..n).map(|_| rng.gen_range(0..8) as f64).collect();
            let labels: Vec<bool> = (0..n).map(|_| rng.gen_bool(0.3)).collect();
            let n_pos = labels.iter().filter(|&&l| l).count();
            if n_pos == 0 || n_pos == n {
                continue;
            }
            // AUC: pairwise wins + ties/2
            let mut wins = 0.0;
            for i in (0..n).filter(|&i| labels[i]) {
                for j in (0..n).filter(|&j| !labels[j]) {
                    wins += if scores[i] > scores[j] {
                        1.0
                    } else if scores[i] == scores[j] {
                        0.5
                    } else {
                        0.0
                    };
                }
            }
            let auc = wins / (n_pos * (n - n_pos)) as f64;
            assert!((roc_auc(&scores, &labels).unwrap() - auc).abs() < 1e-12);
            // AP: Σ over distinct thresholds of ΔR · P at "score ≥ threshold"
            let mut thresholds = scores.clone();
            thresholds.sort_by(|a, b| b.total_cmp(a));
            thresholds.dedup();
            let (mut ap, mut prev_r) = (0.0, 0.0);
            for th in thresholds {
                let sel: Vec<usize> = (0..n).filter(|&i| scores[i] >= th).collect();
                let tp = sel.iter().filter(|&&i| labels[i]).count() as f64;
                let r = tp / n_pos as f64;
                ap += (r - prev_r) * tp / sel.len() as f64;
                prev_r = r;
            }
            assert!((average_precision(&scores, &labels).unwrap() - ap).abs() < 1e-12);
        }
    }

    #[test]
    fn degenerate_inputs_are_errors_not_panics() {
        assert!(matches!(
            average_precision(&[], &[]),
            Err(StatsError::Empty(_))
        ));
        assert!(matches!(
            average_precision(&[0.1], &[false]),
            Err(StatsError::Undefined(_))
        ));
        assert!(matches!(
            roc_auc(&[0.1, 0.2], &[true, true]),
            Err(StatsError::Undefined(_))
        ));
        assert!(matches!(
            roc_auc(&[0.1], &[true, false]),
            Err(StatsError::LengthMismatch { .. })
        ));
        assert!(matches!(
            roc_auc(&[f64::NAN, 0.0], &[true, false]),
            Err(StatsError::NonFinite(0))
        ));
    }
}
