//! Shared trajectory builders for the memory tests (not a test file itself).
#![allow(dead_code)]

/// Joint path of dimension 2 where `d_t = speed` when `moving(t)` and 0 otherwise (t ≥ 1).
pub fn joint_path(ticks: usize, moving: impl Fn(usize) -> bool) -> Vec<Vec<f32>> {
    let mut q = vec![vec![0.0f32, 0.0]];
    for t in 1..ticks {
        let mut next = q[t - 1].clone();
        if moving(t) {
            next[0] += 1.0; // exact in f32, so ||Δq|| = 1 without rounding noise
        }
        q.push(next);
    }
    q
}

/// Moving everywhere except on the given `[start, end)` stop intervals.
pub fn stops(ticks: usize, intervals: &[(usize, usize)]) -> Vec<Vec<f32>> {
    let iv = intervals.to_vec();
    joint_path(ticks, move |t| !iv.iter().any(|&(s, e)| t >= s && t < e))
}

/// Pseudo-random feature for a tick, `(tokens, dim)`; distinct ticks are nearly orthogonal.
pub fn feature(tick: u64, tokens: usize, dim: usize) -> Vec<f32> {
    let mut s = tick.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(1);
    (0..tokens * dim)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

/// Reference implementation of the candidate definition in `filter.rs`, over a whole path.
pub fn naive_candidates(q: &[Vec<f32>], w_s: usize, confirm: usize) -> Vec<usize> {
    let n = q.len();
    let d: Vec<Option<f32>> = (0..n)
        .map(|t| {
            (t >= 1).then(|| {
                q[t].iter()
                    .zip(&q[t - 1])
                    .map(|(a, b)| (a - b) * (a - b))
                    .sum::<f32>()
                    .sqrt()
            })
        })
        .collect();
    let mean: Vec<Option<f32>> = (0..n)
        .map(|t| {
            (t >= w_s).then(|| (t + 1 - w_s..=t).map(|j| d[j].unwrap()).sum::<f32>() / w_s as f32)
        })
        .collect();
    (1..n.saturating_sub(confirm))
        .filter(|&c| match (mean[c - 1], mean[c]) {
            (Some(b), Some(m)) => {
                m < b && (1..=confirm).all(|i| mean[c + i].is_some_and(|v| v >= m))
            }
            _ => false,
        })
        .collect()
}
