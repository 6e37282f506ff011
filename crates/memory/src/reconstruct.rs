//! Offline bank reconstruction: runs the online filter over a recorded trajectory so that
//! training sees real banks built by exactly the same code. No file IO, no feature extraction.

use crate::bank::KeyframeBank;
use crate::config::MemoryConfig;
use crate::MemoryError;

/// A recorded trajectory, one row per received observation (tick = row index).
#[derive(Clone, Copy, Debug)]
pub struct RecordedTrajectory<'a> {
    /// Number of joint coordinates per row.
    pub joint_dim: usize,
    /// q_t, `(T, joint_dim)` row-major.
    pub joint_positions: &'a [f32],
    /// F_t, `(T, tokens_per_keyframe * token_dim)` row-major.
    pub features: &'a [f32],
}

impl RecordedTrajectory<'_> {
    fn ticks(&self, feature_len: usize) -> Result<usize, MemoryError> {
        if self.joint_dim == 0 || self.joint_positions.len() % self.joint_dim != 0 {
            return Err(MemoryError::TrajectoryShape {
                why: "joint_positions length is not a multiple of joint_dim",
            });
        }
        let t = self.joint_positions.len() / self.joint_dim;
        if self.features.len() != t * feature_len {
            return Err(MemoryError::TrajectoryShape {
                why: "features length differs from T * feature_len",
            });
        }
        Ok(t)
    }
}

/// The bank after processing observation `tick` (what the policy and risk head see at `tick`)
/// for every tick of the trajectory.
pub fn reconstruct_all(
    cfg: &MemoryConfig,
    token_dim: usize,
    trajectory: RecordedTrajectory<'_>,
) -> Result<Vec<KeyframeBank>, MemoryError> {
    let mut bank = KeyframeBank::new(cfg.clone(), token_dim)?;
    let t_len = trajectory.ticks(bank.feature_len())?;
    let mut out = Vec::with_capacity(t_len);
    feed(&mut bank, trajectory, t_len, |_, b| out.push(b.clone()))?;
    Ok(out)
}

/// The bank after processing each requested tick, in the order requested.
/// Ticks beyond the trajectory are an error.
pub fn reconstruct_at(
    cfg: &MemoryConfig,
    token_dim: usize,
    trajectory: RecordedTrajectory<'_>,
    at_ticks: &[u64],
) -> Result<Vec<KeyframeBank>, MemoryError> {
    let mut bank = KeyframeBank::new(cfg.clone(), token_dim)?;
    let t_len = trajectory.ticks(bank.feature_len())?;
    if let Some(&bad) = at_ticks.iter().find(|&&t| t >= t_len as u64) {
        return Err(MemoryError::TickOutOfRange {
            tick: bad,
            len: t_len,
        });
    }
    let mut order: Vec<usize> = (0..at_ticks.len()).collect();
    order.sort_by_key(|&i| at_ticks[i]);
    let mut slots: Vec<Option<KeyframeBank>> = vec![None; at_ticks.len()];
    let mut next = 0;
    let last_needed = at_ticks.iter().copied().max().map_or(0, |t| t as usize + 1);
    feed(&mut bank, trajectory, last_needed.min(t_len), |tick, b| {
        while next < order.len() && at_ticks[order[next]] == tick {
            slots[order[next]] = Some(b.clone());
            next += 1;
        }
    })?;
    slots
        .into_iter()
        .map(|s| {
            s.ok_or(MemoryError::TrajectoryShape {
                why: "internal: tick not reached",
            })
        })
        .collect()
}

fn feed(
    bank: &mut KeyframeBank,
    trajectory: RecordedTrajectory<'_>,
    ticks: usize,
    mut visit: impl FnMut(u64, &KeyframeBank),
) -> Result<(), MemoryError> {
    let f_len = bank.feature_len();
    let q_rows = trajectory
        .joint_positions
        .chunks_exact(trajectory.joint_dim);
    let f_rows = trajectory.features.chunks_exact(f_len);
    for (tick, (q, f)) in q_rows.zip(f_rows).take(ticks).enumerate() {
        bank.observe(tick as u64, q, f)?;
        visit(tick as u64, bank);
    }
    Ok(())
}
