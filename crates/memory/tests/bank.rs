mod common;

use checkvla_memory::{CapacityPolicy, KeyframeBank, MemoryConfig, MemoryError, WriteOutcome};
use common::{feature, naive_candidates, stops};

const TOKENS: usize = 2;
const DIM: usize = 4;

fn cfg(budget: usize, policy: CapacityPolicy) -> MemoryConfig {
    MemoryConfig {
        budget,
        tokens_per_keyframe: TOKENS,
        capacity_policy: policy,
        ..MemoryConfig::default()
    }
}

/// Feeds a path with per-tick features from `feat`; returns the bank and all outcomes.
fn feed(
    cfg: MemoryConfig,
    q: &[Vec<f32>],
    feat: impl Fn(u64) -> Vec<f32>,
) -> (KeyframeBank, Vec<WriteOutcome>) {
    let mut bank = KeyframeBank::new(cfg, DIM).unwrap();
    let outcomes = q
        .iter()
        .enumerate()
        .map(|(t, qt)| bank.observe(t as u64, qt, &feat(t as u64)).unwrap())
        .collect();
    (bank, outcomes)
}

fn ticks(bank: &KeyframeBank) -> Vec<u64> {
    bank.entries().iter().map(|e| e.tick).collect()
}

/// Stops of 8 ticks whose candidates fall at `c` (stop starts at c − 4).
fn pauses_at(total: usize, candidates: &[usize]) -> Vec<Vec<f32>> {
    let iv: Vec<(usize, usize)> = candidates.iter().map(|&c| (c - 4, c + 4)).collect();
    let q = stops(total, &iv);
    assert_eq!(naive_candidates(&q, 5, 3), candidates, "test path is wrong");
    q
}

#[test]
fn the_default_config_is_the_papers_except_the_cpu_sized_token_count() {
    let c = MemoryConfig::default();
    assert_eq!(
        (
            c.budget,
            c.tokens_per_keyframe,
            c.pause_window_ticks,
            c.confirm_delay_ticks
        ),
        (8, 4, 5, 3)
    );
    assert_eq!((c.min_write_gap_ticks, c.similarity_threshold), (10, 0.95));
    assert_eq!(c.capacity_policy, CapacityPolicy::EventDriven);
}

#[test]
fn the_config_rejects_unknown_fields_and_bad_values() {
    let err = serde_json::from_str::<MemoryConfig>(r#"{"budgett": 4}"#);
    assert!(err.is_err());
    let ok: MemoryConfig = serde_json::from_str(r#"{"budget": 4}"#).unwrap();
    assert_eq!(ok.budget, 4);
    let bad = MemoryConfig {
        budget: 0,
        ..MemoryConfig::default()
    };
    assert!(matches!(
        KeyframeBank::new(bad, DIM),
        Err(MemoryError::InvalidConfig {
            field: "budget",
            ..
        })
    ));
}

#[test]
fn a_delay_confirmed_write_stores_the_frame_observed_at_the_candidate_tick() {
    let q = pauses_at(40, &[14]);
    let (bank, outcomes) = feed(cfg(8, CapacityPolicy::EventDriven), &q, |t| {
        feature(t, TOKENS, DIM)
    });
    assert_eq!(
        outcomes[17],
        WriteOutcome::Written {
            tick: 14,
            evicted: None
        }
    );
    assert_eq!(bank.entries()[0].tick, 14);
    assert_eq!(bank.entries()[0].tokens, feature(14, TOKENS, DIM));
    assert!(outcomes[..17]
        .iter()
        .all(|o| *o == WriteOutcome::NoCandidate));
}

#[test]
fn a_candidate_closer_than_the_min_gap_to_the_latest_entry_is_rejected() {
    // Candidates at 14 and 22 (gap 8 < 10), then 40 (gap 26 from the latest stored).
    let q = stops(60, &[(10, 15), (18, 26), (36, 44)]);
    assert_eq!(naive_candidates(&q, 5, 3), vec![14, 22, 40]);
    let (bank, outcomes) = feed(cfg(8, CapacityPolicy::EventDriven), &q, |t| {
        feature(t, TOKENS, DIM)
    });
    assert!(outcomes.contains(&WriteOutcome::RejectedTooClose {
        tick: 22,
        latest_tick: 14
    }));
    assert_eq!(ticks(&bank), vec![14, 40]);
}

#[test]
fn a_candidate_too_similar_to_the_latest_entry_is_rejected() {
    let q = pauses_at(80, &[14, 30, 50]);
    let same = feature(0, TOKENS, DIM);
    let (bank, outcomes) = feed(cfg(8, CapacityPolicy::EventDriven), &q, |_| same.clone());
    assert_eq!(ticks(&bank), vec![14]);
    let rejected: Vec<u64> = outcomes
        .iter()
        .filter_map(|o| match o {
            WriteOutcome::RejectedTooSimilar { tick, cosine } => {
                assert!(*cosine >= 0.95);
                Some(*tick)
            }
            _ => None,
        })
        .collect();
    assert_eq!(rejected, vec![30, 50]);
}

#[test]
fn similarity_is_judged_against_the_latest_entry_only() {
    // Features alternate A, B, A: the third equals the first but differs from the latest.
    let q = pauses_at(80, &[14, 30, 50]);
    let (a, b) = (feature(1, TOKENS, DIM), feature(2, TOKENS, DIM));
    let (bank, _) = feed(cfg(8, CapacityPolicy::EventDriven), &q, |t| {
        if (25..45).contains(&t) {
            b.clone()
        } else {
            a.clone()
        }
    });
    assert_eq!(ticks(&bank), vec![14, 30, 50]);
}

#[test]
fn a_full_bank_evicts_the_interior_entry_whose_removal_leaves_the_smallest_gap() {
    let q = pauses_at(110, &[14, 30, 40, 80, 95]);
    let (bank, outcomes) = feed(cfg(3, CapacityPolicy::EventDriven), &q, |t| {
        feature(t, TOKENS, DIM)
    });
    let written: Vec<(u64, Option<u64>)> = outcomes
        .iter()
        .filter_map(|o| match o {
            WriteOutcome::Written { tick, evicted } => Some((*tick, *evicted)),
            _ => None,
        })
        .collect();
    // [14,30,40,80]: dropping 30 leaves gap 26, dropping 40 leaves 50 -> drop 30.
    // [14,40,80,95]: dropping 40 leaves 66, dropping 80 leaves 55 -> drop 80.
    assert_eq!(
        written,
        vec![
            (14, None),
            (30, None),
            (40, None),
            (80, Some(30)),
            (95, Some(80))
        ]
    );
    assert_eq!(ticks(&bank), vec![14, 40, 95]);
}

#[test]
fn eviction_never_drops_the_oldest_or_the_newest_entry() {
    let c: Vec<usize> = (0..12).map(|i| 14 + 16 * i).collect();
    let q = pauses_at(220, &c);
    let (bank, _) = feed(cfg(4, CapacityPolicy::EventDriven), &q, |t| {
        feature(t, TOKENS, DIM)
    });
    let kept = ticks(&bank);
    assert_eq!(kept.len(), 4);
    assert_eq!(kept[0], 14);
    assert_eq!(*kept.last().unwrap(), *c.last().unwrap() as u64);
}

#[test]
fn recent_fifo_drops_the_oldest_entry() {
    let q = pauses_at(110, &[14, 30, 40, 80, 95]);
    let (bank, _) = feed(cfg(3, CapacityPolicy::RecentFifo), &q, |t| {
        feature(t, TOKENS, DIM)
    });
    assert_eq!(ticks(&bank), vec![40, 80, 95]);
}

#[test]
fn uniform_spacing_keeps_evenly_spread_frames_regardless_of_pauses() {
    let q = stops(200, &[]);
    let (bank, _) = feed(cfg(4, CapacityPolicy::UniformSpaced), &q, |t| {
        feature(t, TOKENS, DIM)
    });
    // Stride 10 -> 20 -> 40 -> 80 as the budget of 4 fills: 0, 80, 160 remain at tick 199.
    assert_eq!(ticks(&bank), vec![0, 80, 160]);
    let gaps: Vec<u64> = ticks(&bank).windows(2).map(|w| w[1] - w[0]).collect();
    assert!(gaps.iter().all(|&g| g == gaps[0]));
}

#[test]
fn the_read_api_rebuilds_positions_from_bank_order_after_eviction() {
    let q = pauses_at(110, &[14, 30, 40, 80, 95]);
    let (bank, _) = feed(cfg(3, CapacityPolicy::EventDriven), &q, |t| {
        feature(t, TOKENS, DIM)
    });
    let read: Vec<(usize, u64)> = bank.read().map(|e| (e.position, e.tick)).collect();
    assert_eq!(read, vec![(0, 14), (1, 40), (2, 95)]);
    assert!(bank.read().all(|e| e.tokens.len() == TOKENS * DIM));
}

#[test]
fn the_summary_of_an_empty_bank_is_flagged_with_zeros_and_the_largest_gap() {
    let bank = KeyframeBank::new(cfg(8, CapacityPolicy::EventDriven), DIM).unwrap();
    let mut v = Vec::new();
    bank.summary_vec(49, &mut v);
    assert_eq!(v.len(), bank.summary_len());
    assert_eq!(v[..3], [0.5, 0.0, 1.0]);
    assert!(v[3..].iter().all(|&x| x == 0.0));
}

#[test]
fn the_summary_carries_gap_count_and_pooled_latest_entry() {
    let q = pauses_at(60, &[14, 30]);
    let (bank, _) = feed(cfg(8, CapacityPolicy::EventDriven), &q, |t| {
        feature(t, TOKENS, DIM)
    });
    let mut v = Vec::new();
    bank.summary_vec(59, &mut v);
    assert_eq!(v[..3], [0.29, 2.0 / 8.0, 0.0]);
    let f = feature(30, TOKENS, DIM);
    for k in 0..DIM {
        assert!((v[3 + k] - (f[k] + f[DIM + k]) / 2.0).abs() < 1e-6);
    }
}

#[test]
fn reset_clears_the_bank_and_the_filter() {
    let q = pauses_at(60, &[14, 30]);
    let (mut bank, _) = feed(cfg(8, CapacityPolicy::EventDriven), &q, |t| {
        feature(t, TOKENS, DIM)
    });
    assert_eq!(bank.len(), 2);
    bank.reset();
    assert!(bank.is_empty());
    assert_eq!(bank.mean_displacement(), None);
    bank.observe(0, &[0.0], &feature(0, TOKENS, DIM)).unwrap();
}

#[test]
fn malformed_inputs_are_errors_not_panics() {
    let mut bank = KeyframeBank::new(cfg(8, CapacityPolicy::EventDriven), DIM).unwrap();
    assert!(matches!(
        bank.observe(0, &[0.0], &[0.0; 3]),
        Err(MemoryError::FeatureLen { .. })
    ));
    bank.observe(5, &[0.0], &feature(5, TOKENS, DIM)).unwrap();
    assert!(matches!(
        bank.observe(5, &[0.0], &feature(5, TOKENS, DIM)),
        Err(MemoryError::TickOrder { .. })
    ));
}

/// A noisy joint path: smooth motion, stops, and small jitter, so descents of Δq̄ happen at
/// many ticks that never become candidates.
fn jittery_path(total: usize) -> Vec<Vec<f32>> {
    let mut s = 12345u64;
    let mut r = move || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((s >> 33) as f32 / (1u64 << 31) as f32) - 0.5
    };
    let mut q = vec![0.0f32; 3];
    (0..total)
        .map(|t| {
            let speed = if (t / 17) % 3 == 0 { 0.0 } else { 0.05 };
            for (k, x) in q.iter_mut().enumerate() {
                *x += speed * (1.0 + k as f32) + 0.004 * r();
            }
            q.clone()
        })
        .collect()
}

#[test]
fn features_only_where_the_bank_wants_them_build_the_same_bank() {
    for policy in [
        CapacityPolicy::EventDriven,
        CapacityPolicy::RecentFifo,
        CapacityPolicy::UniformSpaced,
    ] {
        let q = jittery_path(300);
        let feat = |t: u64| feature(t, TOKENS, DIM);
        let (full, full_out) = feed(cfg(8, policy), &q, feat);
        let mut lazy = KeyframeBank::new(cfg(8, policy), DIM).unwrap();
        let mut computed = 0;
        let lazy_out: Vec<WriteOutcome> = q
            .iter()
            .enumerate()
            .map(|(t, qt)| {
                let t = t as u64;
                let f = lazy.wants_feature(t, qt).then(|| feat(t));
                computed += f.is_some() as usize;
                lazy.observe_maybe(t, qt, f.as_deref()).unwrap()
            })
            .collect();
        assert_eq!(full_out, lazy_out, "{policy:?}");
        assert_eq!(ticks(&full), ticks(&lazy), "{policy:?}");
        assert!(
            !ticks(&full).is_empty(),
            "{policy:?}: the path writes nothing"
        );
        assert!(
            computed < q.len() * 3 / 4,
            "{policy:?}: {computed} of {}",
            q.len()
        );
        // leaving out a feature the bank wants is an error, not a silently different bank
        let mut b = KeyframeBank::new(cfg(8, policy), DIM).unwrap();
        let err = q.iter().enumerate().find_map(|(t, qt)| {
            let t = t as u64;
            let want = b.wants_feature(t, qt);
            let r = b.observe_maybe(t, qt, None);
            want.then_some(r)
        });
        assert!(
            matches!(err, Some(Err(MemoryError::MissingFeature { .. }))),
            "{policy:?}: {err:?}"
        );
    }
}
