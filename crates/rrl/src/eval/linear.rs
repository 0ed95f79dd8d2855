//! Linear solves with `A = I − γ P_π` and its transpose (SPEC §5): dense LU, sparse LU and
//! restarted GMRES, each reporting its relative residual.

use faer::linalg::solvers::Solve;
use faer::{Mat, MatMut, Par};
use rayon::prelude::*;

use crate::model::Pattern;

/// Which linear solver evaluates occupancies and values.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LinearSolver {
    /// Dense LU up to [`DENSE_LIMIT`] states, GMRES above (sparse LU if GMRES fails).
    #[default]
    Auto,
    DenseLu,
    SparseLu,
    Krylov,
}

/// Largest state count that `auto` solves with dense LU.
pub const DENSE_LIMIT: usize = 2000;

/// Settings of the linear solves.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LinearSettings {
    pub solver: LinearSolver,
    /// Relative residual that GMRES must reach (`‖b − Ax‖₂ ≤ tol ‖b‖₂`), default 1e-12.
    pub tolerance: f64,
    /// GMRES iteration limit (matrix-vector products), default 2000.
    pub max_iterations: usize,
    /// GMRES restart length, default 40.
    pub restart: usize,
    /// Relative residual above which a direct solve is reported as failed, default 1e-8.
    pub direct_residual_limit: f64,
}

impl Default for LinearSettings {
    fn default() -> Self {
        LinearSettings {
            solver: LinearSolver::Auto,
            tolerance: 1e-12,
            max_iterations: 2000,
            restart: 40,
            direct_residual_limit: 1e-8,
        }
    }
}

/// A linear solve that failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LinearError {
    #[error("{method} did not converge: relative residual {residual:.3e} after {iterations} iterations (tolerance {tolerance:.1e})")]
    NotConverged {
        method: &'static str,
        iterations: usize,
        residual: f64,
        tolerance: f64,
    },
    #[error("{method} failed: {message}")]
    Failed { method: &'static str, message: String },
    #[error("{method}: the solution has a non-finite entry (relative residual {residual:.3e})")]
    NonFinite { method: &'static str, residual: f64 },
}

/// What a pair of solves did.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct SolveReport {
    pub method: &'static str,
    /// GMRES iterations over both solves (0 for direct methods).
    pub iterations: usize,
    /// Relative residual `‖b − A x‖_∞ / ‖b‖_∞` of the occupancy solve (transpose system).
    pub residual_occupancy: f64,
    /// Relative residual of the value solve.
    pub residual_value: f64,
}

/// `P_π` as weights over the kernel's pattern: entry `k` of state `s`'s rows carries
/// `π(a|s) p(s'|s,a)`; rows of one state together are one row of `P_π`.
pub(crate) struct PolicyMatrix<'a> {
    pub pattern: &'a Pattern,
    pub weights: &'a [f64],
    pub gamma: f64,
}

/// Rows per rayon task in matrix-vector products; fixed so results do not depend on threads.
const ROW_CHUNK: usize = 4096;

impl PolicyMatrix<'_> {
    fn n(&self) -> usize {
        self.pattern.n_states()
    }

    /// `y = x − γ P_π x`.
    pub fn apply(&self, x: &[f64], y: &mut [f64]) {
        let (ptr, cols, w, g) = (self.pattern.row_ptr(), self.pattern.cols(), self.weights, self.gamma);
        let na = self.pattern.n_actions();
        let body = |s0: usize, out: &mut [f64]| {
            for (i, yi) in out.iter_mut().enumerate() {
                let s = s0 + i;
                let mut acc = 0.0;
                for k in ptr[s * na]..ptr[(s + 1) * na] {
                    acc += w[k] * x[cols[k] as usize];
                }
                *yi = x[s] - g * acc;
            }
        };
        if self.n() > ROW_CHUNK {
            y.par_chunks_mut(ROW_CHUNK)
                .enumerate()
                .for_each(|(c, out)| body(c * ROW_CHUNK, out));
        } else {
            body(0, y);
        }
    }

    /// `y = x − γ P_πᵀ x`.
    pub fn apply_transpose(&self, x: &[f64], y: &mut [f64]) {
        let t = self.pattern.transpose();
        let (w, g) = (self.weights, self.gamma);
        let body = |s0: usize, out: &mut [f64]| {
            for (i, yi) in out.iter_mut().enumerate() {
                let s = s0 + i;
                let mut acc = 0.0;
                for j in t.ptr[s]..t.ptr[s + 1] {
                    acc += w[t.entry[j] as usize] * x[t.source[j] as usize];
                }
                *yi = x[s] - g * acc;
            }
        };
        if self.n() > ROW_CHUNK {
            y.par_chunks_mut(ROW_CHUNK)
                .enumerate()
                .for_each(|(c, out)| body(c * ROW_CHUNK, out));
        } else {
            body(0, y);
        }
    }

    /// Relative residual `‖b − A x‖_∞ / ‖b‖_∞` (`A` or `Aᵀ`), using `tmp` as scratch.
    pub fn residual(&self, transpose: bool, x: &[f64], b: &[f64], tmp: &mut [f64]) -> f64 {
        if transpose {
            self.apply_transpose(x, tmp);
        } else {
            self.apply(x, tmp);
        }
        let num = tmp.iter().zip(b).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        let den = b.iter().map(|v| v.abs()).fold(0.0, f64::max);
        if den > 0.0 {
            num / den
        } else {
            num
        }
    }
}

/// Reusable buffers and the current factorization for the linear solves.
#[derive(Default)]
pub(crate) struct LinearWorkspace {
    dense: Option<Mat<f64>>,
    perm: Vec<usize>,
    perm_inv: Vec<usize>,
    mem: Option<faer::dyn_stack::MemBuffer>,
    mem_n: usize,
    sparse: Option<faer::sparse::linalg::solvers::Lu<usize, f64>>,
    method: Option<LinearSolver>,
    gmres: Gmres,
    tmp: Vec<f64>,
}

impl LinearWorkspace {
    /// Chooses the method for `m` and factors `A` when the method is direct.
    pub fn prepare(&mut self, m: &PolicyMatrix<'_>, settings: &LinearSettings) -> Result<(), LinearError> {
        let n = m.n();
        let method = match settings.solver {
            LinearSolver::Auto if n <= DENSE_LIMIT => LinearSolver::DenseLu,
            LinearSolver::Auto => LinearSolver::Krylov,
            other => other,
        };
        match method {
            LinearSolver::DenseLu => self.factor_dense(m),
            LinearSolver::SparseLu => self.factor_sparse(m)?,
            _ => {}
        }
        self.method = Some(method);
        Ok(())
    }

    /// Solves `A x = b` (or `Aᵀ x = b`) with the prepared method; returns GMRES iterations
    /// (0 for direct methods) and the relative residual `‖b − A x‖_∞ / ‖b‖_∞`.
    pub fn solve(
        &mut self,
        m: &PolicyMatrix<'_>,
        settings: &LinearSettings,
        transpose: bool,
        b: &[f64],
        x: &mut [f64],
    ) -> Result<(usize, f64), LinearError> {
        let method = self.method.expect("prepare() before solve()");
        let mut iterations = 0;
        match method {
            LinearSolver::DenseLu => self.solve_dense(transpose, b, x),
            LinearSolver::SparseLu => self.solve_sparse(transpose, b, x),
            _ => match self.gmres.solve(m, transpose, b, x, settings) {
                Ok(it) => iterations = it,
                Err(e) if settings.solver == LinearSolver::Auto => {
                    // Auto falls back to a direct sparse solve rather than fail.
                    self.factor_sparse(m).map_err(|_| e)?;
                    self.method = Some(LinearSolver::SparseLu);
                    self.solve_sparse(transpose, b, x);
                }
                Err(e) => return Err(e),
            },
        }
        let name = self.method_name();
        self.tmp.resize(m.n(), 0.0);
        let residual = m.residual(transpose, x, b, &mut self.tmp);
        if !residual.is_finite() || x.iter().any(|v| !v.is_finite()) {
            return Err(LinearError::NonFinite { method: name, residual });
        }
        if name != "gmres" && residual > settings.direct_residual_limit {
            return Err(LinearError::NotConverged {
                method: name,
                iterations: 0,
                residual,
                tolerance: settings.direct_residual_limit,
            });
        }
        Ok((iterations, residual))
    }

    pub fn method_name(&self) -> &'static str {
        match self.method {
            Some(LinearSolver::DenseLu) => "dense-lu",
            Some(LinearSolver::SparseLu) => "sparse-lu",
            Some(_) => "gmres",
            None => "none",
        }
    }

    fn factor_dense(&mut self, m: &PolicyMatrix<'_>) {
        use faer::linalg::lu::partial_pivoting::{factor, solve};
        let n = m.n();
        let par = dense_par(n);
        let a = self.dense.get_or_insert_with(|| Mat::zeros(n, n));
        if a.nrows() != n {
            *a = Mat::zeros(n, n);
        }
        // B = Aᵀ, so that row s of A is the contiguous column s of B.
        let (ptr, cols, na) = (m.pattern.row_ptr(), m.pattern.cols(), m.pattern.n_actions());
        for s in 0..n {
            let col = a.col_as_slice_mut(s);
            col.fill(0.0);
            col[s] = 1.0;
            for k in ptr[s * na]..ptr[(s + 1) * na] {
                col[cols[k] as usize] -= m.gamma * m.weights[k];
            }
        }
        self.perm.resize(n, 0);
        self.perm_inv.resize(n, 0);
        if self.mem.is_none() || self.mem_n != n {
            let req = factor::lu_in_place_scratch::<usize, f64>(n, n, par, Default::default())
                .or(solve::solve_in_place_scratch::<usize, f64>(n, 1, par))
                .or(solve::solve_transpose_in_place_scratch::<usize, f64>(n, 1, par));
            self.mem = Some(faer::dyn_stack::MemBuffer::new(req));
            self.mem_n = n;
        }
        let mem = self.mem.as_mut().expect("allocated above");
        factor::lu_in_place(
            a.as_mut(),
            &mut self.perm,
            &mut self.perm_inv,
            par,
            faer::dyn_stack::MemStack::new(mem),
            Default::default(),
        );
    }

    fn solve_dense(&mut self, transpose: bool, b: &[f64], x: &mut [f64]) {
        use faer::linalg::lu::partial_pivoting::solve;
        let lu = self.dense.as_ref().expect("factored").as_ref();
        let n = lu.nrows();
        let par = dense_par(n);
        // SAFETY: perm and perm_inv were written by lu_in_place as inverse permutations.
        let perm = unsafe { faer::perm::PermRef::new_unchecked(&self.perm, &self.perm_inv, n) };
        let stack = faer::dyn_stack::MemStack::new(self.mem.as_mut().expect("allocated"));
        x.copy_from_slice(b);
        // B = Aᵀ: the transpose system Aᵀ x = b is a plain solve with B.
        if transpose {
            solve::solve_in_place(lu, lu, perm, col_mut(x), par, stack);
        } else {
            solve::solve_transpose_in_place(lu, lu, perm, col_mut(x), par, stack);
        }
    }

    fn factor_sparse(&mut self, m: &PolicyMatrix<'_>) -> Result<(), LinearError> {
        use faer::sparse::{SparseColMat, Triplet};
        let n = m.n();
        let (ptr, cols, na) = (m.pattern.row_ptr(), m.pattern.cols(), m.pattern.n_actions());
        let mut trip = Vec::with_capacity(m.weights.len() + n);
        for s in 0..n {
            trip.push(Triplet::new(s, s, 1.0));
            for k in ptr[s * na]..ptr[(s + 1) * na] {
                trip.push(Triplet::new(s, cols[k] as usize, -m.gamma * m.weights[k]));
            }
        }
        let fail = |message: String| LinearError::Failed {
            method: "sparse-lu",
            message,
        };
        let a = SparseColMat::<usize, f64>::try_new_from_triplets(n, n, &trip).map_err(|e| fail(format!("{e:?}")))?;
        self.sparse = Some(a.sp_lu().map_err(|e| fail(format!("{e:?}")))?);
        Ok(())
    }

    fn solve_sparse(&mut self, transpose: bool, b: &[f64], x: &mut [f64]) {
        let lu = self.sparse.as_ref().expect("factored");
        x.copy_from_slice(b);
        if transpose {
            lu.solve_transpose_in_place(col_mut(x));
        } else {
            lu.solve_in_place(col_mut(x));
        }
    }
}

fn dense_par(n: usize) -> Par {
    if n >= 256 {
        Par::rayon(0)
    } else {
        Par::Seq
    }
}

fn col_mut(x: &mut [f64]) -> MatMut<'_, f64> {
    let n = x.len();
    faer::MatMut::from_column_major_slice_mut(x, n, 1)
}

/// Restarted GMRES with modified Gram–Schmidt and Givens rotations; all reductions sequential
/// so that results are identical for any thread count.
#[derive(Default)]
struct Gmres {
    basis: Vec<Vec<f64>>,
    h: Vec<f64>,
    cs: Vec<f64>,
    sn: Vec<f64>,
    g: Vec<f64>,
    r: Vec<f64>,
    w: Vec<f64>,
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

impl Gmres {
    fn solve(
        &mut self,
        m: &PolicyMatrix<'_>,
        transpose: bool,
        b: &[f64],
        x: &mut [f64],
        s: &LinearSettings,
    ) -> Result<usize, LinearError> {
        let n = b.len();
        let k_max = s.restart.max(1).min(n.max(1));
        self.basis.resize_with(k_max + 1, Vec::new);
        for v in &mut self.basis {
            v.resize(n, 0.0);
        }
        self.h.resize((k_max + 1) * k_max, 0.0);
        self.cs.resize(k_max, 0.0);
        self.sn.resize(k_max, 0.0);
        self.g.resize(k_max + 1, 0.0);
        self.r.resize(n, 0.0);
        self.w.resize(n, 0.0);
        let apply = |x: &[f64], y: &mut [f64]| {
            if transpose {
                m.apply_transpose(x, y)
            } else {
                m.apply(x, y)
            }
        };
        let bnorm = dot(b, b).sqrt();
        // Start from x = b: the Neumann series' first term, and exact for γ = 0.
        x.copy_from_slice(b);
        if bnorm == 0.0 {
            return Ok(0);
        }
        let tol = s.tolerance * bnorm;
        let mut iters = 0;
        loop {
            apply(x, &mut self.r);
            for (ri, bi) in self.r.iter_mut().zip(b) {
                *ri = bi - *ri;
            }
            let beta = dot(&self.r, &self.r).sqrt();
            if beta <= tol {
                return Ok(iters);
            }
            if iters >= s.max_iterations {
                return Err(LinearError::NotConverged {
                    method: "gmres",
                    iterations: iters,
                    residual: beta / bnorm,
                    tolerance: s.tolerance,
                });
            }
            for (v, r) in self.basis[0].iter_mut().zip(&self.r) {
                *v = r / beta;
            }
            self.g.iter_mut().for_each(|g| *g = 0.0);
            self.g[0] = beta;
            let mut k_used = 0;
            for j in 0..k_max {
                let (head, tail) = self.basis.split_at_mut(j + 1);
                apply(&head[j], &mut self.w);
                iters += 1;
                for (i, vi) in head.iter().enumerate() {
                    let hij = dot(&self.w, vi);
                    self.h[i * k_max + j] = hij;
                    for (wk, vk) in self.w.iter_mut().zip(vi) {
                        *wk -= hij * vk;
                    }
                }
                let hn = dot(&self.w, &self.w).sqrt();
                self.h[(j + 1) * k_max + j] = hn;
                if hn > 0.0 {
                    for (t, wk) in tail[0].iter_mut().zip(&self.w) {
                        *t = wk / hn;
                    }
                }
                for i in 0..j {
                    let (a, b2) = (self.h[i * k_max + j], self.h[(i + 1) * k_max + j]);
                    self.h[i * k_max + j] = self.cs[i] * a + self.sn[i] * b2;
                    self.h[(i + 1) * k_max + j] = -self.sn[i] * a + self.cs[i] * b2;
                }
                let (a, b2) = (self.h[j * k_max + j], self.h[(j + 1) * k_max + j]);
                let rr = a.hypot(b2);
                self.cs[j] = if rr == 0.0 { 1.0 } else { a / rr };
                self.sn[j] = if rr == 0.0 { 0.0 } else { b2 / rr };
                self.h[j * k_max + j] = rr;
                self.h[(j + 1) * k_max + j] = 0.0;
                self.g[j + 1] = -self.sn[j] * self.g[j];
                self.g[j] *= self.cs[j];
                k_used = j + 1;
                if self.g[j + 1].abs() <= tol || hn == 0.0 || iters >= s.max_iterations {
                    break;
                }
            }
            // Back substitution for the Krylov coefficients, then the update.
            let mut y = vec![0.0; k_used];
            for i in (0..k_used).rev() {
                let mut acc = self.g[i];
                for l in i + 1..k_used {
                    acc -= self.h[i * k_max + l] * y[l];
                }
                y[i] = acc / self.h[i * k_max + i];
            }
            for (i, yi) in y.iter().enumerate() {
                for (xk, vk) in x.iter_mut().zip(&self.basis[i]) {
                    *xk += yi * vk;
                }
            }
        }
    }
}
