//! The Bundle Adjustment in the Large (BAL) problem as one more residual block of the engine:
//! a 9-parameter Snavely camera (angle-axis rotation, translation, f, k1, k2) observing
//! 3-D points, as in Ceres' `bundle_adjuster` (no loss, no gauge fixing). Used to measure the
//! solver against Ceres on real problems.

use std::io::{BufRead, Write};
use std::path::Path;

use super::lsq::{Params, Problem, ResidualBlock};
use crate::geometry::{exp_so3, skew, Mat3, Vec3};

pub struct BalProblem {
    pub num_cameras: usize,
    pub num_points: usize,
    /// (camera, point, x, y)
    pub observations: Vec<(usize, usize, f64, f64)>,
    pub initial: Params,
    dims: Vec<usize>,
    elim: Vec<bool>,
    residuals: Vec<ResidualBlock>,
}

#[derive(Debug, thiserror::Error)]
pub enum BalError {
    #[error("{file}: {message}")]
    Format { file: String, message: String },
    #[error("{file}: {source}")]
    Io { file: String, source: std::io::Error },
}

/// Left Jacobian of SO(3): `exp(φ + δ) ≈ exp(J_l(φ) δ) exp(φ)`.
fn so3_left_jacobian(phi: &Vec3) -> Mat3 {
    let t = phi.norm();
    let k = skew(phi);
    if t < 1e-8 {
        return Mat3::identity() + 0.5 * k + k * k / 6.0;
    }
    Mat3::identity() + (1.0 - t.cos()) / (t * t) * k + (t - t.sin()) / (t * t * t) * k * k
}

/// Entries of the per-thread rotation memo (direct-mapped by camera index).
const ROTATION_MEMO: usize = 4096;

/// One memo entry: the angle-axis bits it holds and `exp(φ)`, with `J_l(φ)` once asked for.
type RotationEntry = ([u64; 3], Mat3, Option<Mat3>);

thread_local! {
    /// `exp(φ)` and `J_l(φ)` of the cameras this thread evaluated last. A camera is observed
    /// by hundreds of points: its rotation and left Jacobian are computed once per thread and
    /// parameter value instead of once per observation. The entry is keyed by the exact bits
    /// of φ (both are functions of φ alone), so a stale or colliding entry is never used.
    static ROTATIONS: std::cell::RefCell<Vec<Option<RotationEntry>>> =
        std::cell::RefCell::new(vec![None; ROTATION_MEMO]);
}

/// `(exp(φ), J_l(φ) if with_jacobian)` of camera `c`'s angle-axis `phi`, memoised.
fn rotation_of(c: usize, phi: &Vec3, with_jacobian: bool) -> (Mat3, Option<Mat3>) {
    let key = [phi[0].to_bits(), phi[1].to_bits(), phi[2].to_bits()];
    ROTATIONS.with(|m| {
        let mut m = m.borrow_mut();
        let e = &mut m[c % ROTATION_MEMO];
        match e {
            Some((k, r, jl)) if *k == key => {
                if with_jacobian && jl.is_none() {
                    *jl = Some(so3_left_jacobian(phi));
                }
                (*r, *jl)
            }
            _ => {
                let r = exp_so3(phi);
                let jl = with_jacobian.then(|| so3_left_jacobian(phi));
                *e = Some((key, r, jl));
                (r, jl)
            }
        }
    })
}

impl BalProblem {
    pub fn read(path: &Path) -> Result<Self, BalError> {
        let file = path.display().to_string();
        let f = std::fs::File::open(path).map_err(|source| BalError::Io { file: file.clone(), source })?;
        let mut tokens = Vec::new();
        for line in std::io::BufReader::new(f).lines() {
            let line = line.map_err(|source| BalError::Io { file: file.clone(), source })?;
            tokens.extend(line.split_whitespace().map(str::to_string));
        }
        let mut it = tokens.into_iter();
        let mut next = |what: &str| -> Result<String, BalError> {
            it.next()
                .ok_or_else(|| BalError::Format { file: file.clone(), message: format!("file ends before {what}") })
        };
        let parse_usize = |s: String, what: &str| -> Result<usize, BalError> {
            s.parse().map_err(|_| BalError::Format {
                file: path.display().to_string(),
                message: format!("{what}: expected an integer, found `{s}`"),
            })
        };
        let parse_f64 = |s: String, what: &str| -> Result<f64, BalError> {
            s.parse().map_err(|_| BalError::Format {
                file: path.display().to_string(),
                message: format!("{what}: expected a number, found `{s}`"),
            })
        };
        let nc = parse_usize(next("the camera count")?, "camera count")?;
        let np = parse_usize(next("the point count")?, "point count")?;
        let no = parse_usize(next("the observation count")?, "observation count")?;
        let mut observations = Vec::with_capacity(no);
        for k in 0..no {
            let c = parse_usize(next("an observation")?, "camera index")?;
            let p = parse_usize(next("an observation")?, "point index")?;
            let x = parse_f64(next("an observation")?, "observation x")?;
            let y = parse_f64(next("an observation")?, "observation y")?;
            if c >= nc || p >= np {
                return Err(BalError::Format {
                    file: file.clone(),
                    message: format!("observation {k}: camera {c} / point {p} out of range"),
                });
            }
            observations.push((c, p, x, y));
        }
        let mut dims = vec![9; nc];
        dims.extend(std::iter::repeat_n(3, np));
        let mut initial = Params::new(&dims);
        for v in initial.values.iter_mut() {
            *v = parse_f64(next("a parameter")?, "parameter")?;
        }
        Ok(Self::new(nc, np, observations, initial))
    }

    pub fn new(
        num_cameras: usize,
        num_points: usize,
        observations: Vec<(usize, usize, f64, f64)>,
        initial: Params,
    ) -> Self {
        let mut dims = vec![9; num_cameras];
        dims.extend(std::iter::repeat_n(3, num_points));
        let mut elim = vec![false; num_cameras];
        elim.extend(std::iter::repeat_n(true, num_points));
        let residuals = observations
            .iter()
            .map(|&(c, p, _, _)| ResidualBlock { dim: 2, params: vec![c, num_cameras + p], robust: false })
            .collect();
        Self { num_cameras, num_points, observations, initial, dims, elim, residuals }
    }

    pub fn write(&self, path: &Path, x: &Params) -> std::io::Result<()> {
        let mut out = std::io::BufWriter::new(std::fs::File::create(path)?);
        writeln!(out, "{} {} {}", self.num_cameras, self.num_points, self.observations.len())?;
        for (c, p, u, v) in &self.observations {
            writeln!(out, "{c} {p} {u:e} {v:e}")?;
        }
        for v in &x.values {
            writeln!(out, "{v:e}")?;
        }
        out.flush()
    }
}

impl Problem for BalProblem {
    fn param_dims(&self) -> &[usize] {
        &self.dims
    }
    fn eliminated(&self) -> &[bool] {
        &self.elim
    }
    fn residual_blocks(&self) -> &[ResidualBlock] {
        &self.residuals
    }
    fn evaluate(&self, k: usize, x: &Params, r: &mut [f64], jac: Option<&mut [f64]>) {
        let (c, p, u, v) = self.observations[k];
        let cam = x.block(c);
        let aa = Vec3::new(cam[0], cam[1], cam[2]);
        let t = Vec3::new(cam[3], cam[4], cam[5]);
        let (f, k1, k2) = (cam[6], cam[7], cam[8]);
        let xp = x.vec3(self.num_cameras + p);
        let (rot, jl) = rotation_of(c, &aa, jac.is_some());
        let rx = rot * xp;
        let pc = rx + t;
        // BAL: p = −P / P_z, distortion 1 + k1‖p‖² + k2‖p‖⁴, predicted = f·d·p.
        let iz = -1.0 / pc[2];
        let (px, py) = (pc[0] * iz, pc[1] * iz);
        let n2 = px * px + py * py;
        let d = 1.0 + k1 * n2 + k2 * n2 * n2;
        r[0] = f * d * px - u;
        r[1] = f * d * py - v;
        let Some(jac) = jac else { return };
        // ∂(pred)/∂(px, py)
        let dd = k1 + 2.0 * k2 * n2; // ∂d/∂n2
        let a00 = f * (d + 2.0 * px * px * dd);
        let a01 = f * 2.0 * px * py * dd;
        let a11 = f * (d + 2.0 * py * py * dd);
        // ∂(px, py)/∂P
        let b = [[iz, 0.0, px * iz], [0.0, iz, py * iz]];
        let mut dpred_dp = [[0.0; 3]; 2];
        for j in 0..3 {
            dpred_dp[0][j] = a00 * b[0][j] + a01 * b[1][j];
            dpred_dp[1][j] = a01 * b[0][j] + a11 * b[1][j];
        }
        // ∂P/∂aa = −[R X]× J_l(aa); ∂P/∂t = I; ∂P/∂X = R.
        let dp_daa = -skew(&rx) * jl.expect("asked for with the Jacobian");
        for row in 0..2 {
            let o = row * 12;
            for j in 0..3 {
                jac[o + j] = (0..3).map(|m| dpred_dp[row][m] * dp_daa[(m, j)]).sum();
                jac[o + 3 + j] = dpred_dp[row][j];
                jac[o + 9 + j] = (0..3).map(|m| dpred_dp[row][m] * rot[(m, j)]).sum();
            }
        }
        let p_row = [px, py];
        for row in 0..2 {
            let o = row * 12;
            jac[o + 6] = d * p_row[row];
            jac[o + 7] = f * n2 * p_row[row];
            jac[o + 8] = f * n2 * n2 * p_row[row];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jacobian_matches_central_differences() {
        let mut x = Params::new(&[9, 3]);
        x.block_mut(0).copy_from_slice(&[0.1, -0.2, 0.3, 0.5, -0.4, -8.0, 500.0, -1e-1, 2e-2]);
        x.block_mut(1).copy_from_slice(&[1.0, 2.0, -3.0]);
        let prob = BalProblem::new(1, 1, vec![(0, 0, 10.0, -20.0)], x.clone());
        let mut r = [0.0; 2];
        let mut jac = [0.0; 24];
        prob.evaluate(0, &x, &mut r, Some(&mut jac));
        for i in 0..12 {
            let h = 1e-6 * x.values[i].abs().max(1.0);
            let (mut xp, mut xm) = (x.clone(), x.clone());
            xp.values[i] += h;
            xm.values[i] -= h;
            let (mut rp, mut rm) = ([0.0; 2], [0.0; 2]);
            prob.evaluate(0, &xp, &mut rp, None);
            prob.evaluate(0, &xm, &mut rm, None);
            for row in 0..2 {
                let fd = (rp[row] - rm[row]) / (2.0 * h);
                let an = jac[row * 12 + i];
                assert!((fd - an).abs() < 1e-5 * fd.abs().max(1.0), "∂r{row}/∂x{i}: {an} vs {fd}");
            }
        }
    }

    #[test]
    fn reads_and_writes_bal_and_rejects_garbage() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("p.txt");
        let mut text = String::from("1 1 1\n0 0 1.5 -2.5\n");
        for v in [0.0, 0.0, 0.0, 0.0, 0.0, -10.0, 100.0, 0.0, 0.0, 0.1, 0.2, 0.3] {
            text += &format!("{v}\n");
        }
        std::fs::write(&p, &text).unwrap();
        let prob = BalProblem::read(&p).unwrap();
        assert_eq!((prob.num_cameras, prob.num_points, prob.observations.len()), (1, 1, 1));
        let q = d.path().join("q.txt");
        prob.write(&q, &prob.initial).unwrap();
        let back = BalProblem::read(&q).unwrap();
        assert_eq!(back.initial.values, prob.initial.values);
        std::fs::write(&p, "1 1 1\n0 3 1 2\n").unwrap();
        assert!(BalProblem::read(&p).err().unwrap().to_string().contains("out of range"));
        std::fs::write(&p, "1 1\n").unwrap();
        assert!(BalProblem::read(&p).err().unwrap().to_string().contains("file ends"));
    }

    /// On the real BAL problem dubrovnik-3-7 the iterative Schur solver reaches the direct
    /// solver's cost (the gauge is free, so only the cost and the reprojections are unique).
    #[test]
    fn iterative_schur_reaches_the_direct_cost_on_dubrovnik_3_7() {
        use crate::adjust::lsq::{LinearSolver, Solver, SolverOptions};
        let p = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data/bal/dubrovnik-3-7-pre.txt");
        if !p.exists() && std::env::var_os("ISOPIPE_ALLOW_MISSING_DATA").is_some() {
            return;
        }
        let prob = BalProblem::read(&p).unwrap();
        let solve = |ls: LinearSolver| {
            let mut x = prob.initial.clone();
            let mut solver = Solver::new(&prob).unwrap();
            let o = SolverOptions { linear_solver: ls, max_iterations: 200, ..Default::default() };
            let s = solver.solve(&mut x, &o).unwrap();
            (x, s)
        };
        let (_, sd) = solve(LinearSolver::Direct);
        let (_, si) = solve(LinearSolver::IterativeSchur);
        // dubrovnik-3-7 is consistent (its minimum is 0): the costs are compared to the start.
        let rel = (si.final_cost - sd.final_cost).abs() / sd.initial_cost;
        eprintln!(
            "dubrovnik-3-7: {:.6e} → direct {:.12e} ({} it), iterative {:.12e} ({} it, {} CG)",
            sd.initial_cost,
            sd.final_cost,
            sd.iterations.len(),
            si.final_cost,
            si.iterations.len(),
            si.iterations.iter().map(|i| i.cg_iterations).sum::<usize>()
        );
        assert!(sd.converged && si.converged, "{} / {}", sd.termination, si.termination);
        assert!(sd.final_cost < 1e-12 * sd.initial_cost && si.final_cost < 1e-12 * si.initial_cost);
        assert!(rel <= 1e-9, "cost differs by {rel:e}");
    }
}
