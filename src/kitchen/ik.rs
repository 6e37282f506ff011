//! Damped least-squares inverse kinematics on a site Jacobian (`mj_jacSite`): the end-effector
//! controller that turns a desired position and yaw change into joint-position changes.
//! Pure math on row-major Jacobians; no MuJoCo calls here.

/// Solve dq = Jᵀ (J Jᵀ + λ² I)⁻¹ e for the task rows (dx, dy, dz, dyaw).
/// `jacp`, `jacr`: `(3, nv)` row-major translational/rotational Jacobians of the site.
/// `dofs`: the columns (qvel addresses) the controller may move, in output order.
/// `task`: desired change [dx, dy, dz] of the site in the world frame (m) and dyaw (rad,
/// about world z). `weights` scale the task rows (e.g. less weight on yaw).
/// Returns dq for `dofs`.
pub fn dls_step(
    jacp: &[f64],
    jacr: &[f64],
    nv: usize,
    dofs: &[usize],
    task: [f64; 4],
    weights: [f64; 4],
    damping: f64,
) -> Vec<f64> {
    let n = dofs.len();
    // J: (4, n)
    let mut j = vec![0.0; 4 * n];
    for (c, &d) in dofs.iter().enumerate() {
        for r in 0..3 {
            j[r * n + c] = weights[r] * jacp[r * nv + d];
        }
        j[3 * n + c] = weights[3] * jacr[2 * nv + d];
    }
    let e: Vec<f64> = (0..4).map(|r| weights[r] * task[r]).collect();
    // A = J Jᵀ + λ² I (4x4, symmetric positive definite)
    let mut a = [[0.0f64; 4]; 4];
    for r in 0..4 {
        for s in 0..4 {
            a[r][s] = (0..n).map(|c| j[r * n + c] * j[s * n + c]).sum::<f64>();
        }
        a[r][r] += damping * damping;
    }
    let y = solve4(a, [e[0], e[1], e[2], e[3]]);
    (0..n)
        .map(|c| (0..4).map(|r| j[r * n + c] * y[r]).sum())
        .collect()
}

/// Gaussian elimination with partial pivoting for a 4x4 system.
#[allow(clippy::needless_range_loop)] // row/column indices read as the textbook algorithm
fn solve4(mut a: [[f64; 4]; 4], mut b: [f64; 4]) -> [f64; 4] {
    for col in 0..4 {
        let piv = (col..4)
            .max_by(|&i, &k| a[i][col].abs().total_cmp(&a[k][col].abs()))
            .unwrap();
        a.swap(col, piv);
        b.swap(col, piv);
        let p = a[col][col];
        if p.abs() < 1e-300 {
            continue;
        }
        for r in col + 1..4 {
            let f = a[r][col] / p;
            for c in col..4 {
                a[r][c] -= f * a[col][c];
            }
            b[r] -= f * b[col];
        }
    }
    let mut x = [0.0; 4];
    for r in (0..4).rev() {
        let s: f64 = (r + 1..4).map(|c| a[r][c] * x[c]).sum();
        x[r] = if a[r][r].abs() < 1e-300 {
            0.0
        } else {
            (b[r] - s) / a[r][r]
        };
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Planar 3-link arm in the x-y plane (links 0.4, 0.3, 0.2): site position and Jacobians.
    fn planar(q: &[f64; 3]) -> ([f64; 3], Vec<f64>, Vec<f64>) {
        let l = [0.4, 0.3, 0.2];
        let mut angle = 0.0;
        let mut p = [0.0; 3];
        let mut joints = Vec::new();
        for i in 0..3 {
            joints.push(p);
            angle += q[i];
            p[0] += l[i] * angle.cos();
            p[1] += l[i] * angle.sin();
        }
        let nv = 3;
        let mut jacp = vec![0.0; 3 * nv];
        let mut jacr = vec![0.0; 3 * nv];
        for i in 0..3 {
            // z-axis hinge: v = ω × (p − joint)
            jacp[i] = -(p[1] - joints[i][1]);
            jacp[nv + i] = p[0] - joints[i][0];
            jacr[2 * nv + i] = 1.0;
        }
        (p, jacp, jacr)
    }

    #[test]
    fn dls_steps_converge_to_a_reachable_target() {
        let mut q = [0.3, 0.4, -0.2];
        let target = [0.5, 0.4, 0.0];
        for _ in 0..200 {
            let (p, jp, jr) = planar(&q);
            let dx = [(target[0] - p[0]) * 0.5, (target[1] - p[1]) * 0.5, 0.0, 0.0];
            let dq = dls_step(&jp, &jr, 3, &[0, 1, 2], dx, [1.0, 1.0, 1.0, 0.0], 0.05);
            for i in 0..3 {
                q[i] += dq[i];
            }
        }
        let (p, _, _) = planar(&q);
        assert!(
            (p[0] - target[0]).abs() < 1e-3 && (p[1] - target[1]).abs() < 1e-3,
            "{p:?}"
        );
    }

    #[test]
    fn damping_keeps_steps_bounded_at_a_singularity() {
        // fully stretched arm, asked to move further out: the Jacobian loses rank
        let q = [0.0, 0.0, 0.0];
        let (_, jp, jr) = planar(&q);
        let dq = dls_step(
            &jp,
            &jr,
            3,
            &[0, 1, 2],
            [0.5, 0.0, 0.0, 0.0],
            [1.0, 1.0, 1.0, 0.0],
            0.05,
        );
        assert!(dq.iter().all(|x| x.is_finite() && x.abs() < 1.0), "{dq:?}");
    }

    #[test]
    fn yaw_row_rotates_the_site() {
        let q = [0.3, 0.4, -0.2];
        let (_, jp, jr) = planar(&q);
        let dq = dls_step(
            &jp,
            &jr,
            3,
            &[0, 1, 2],
            [0.0, 0.0, 0.0, 0.1],
            [1.0, 1.0, 1.0, 1.0],
            0.01,
        );
        let dyaw: f64 = dq.iter().sum();
        assert!((dyaw - 0.1).abs() < 0.01, "{dyaw}");
    }
}
