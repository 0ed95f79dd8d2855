//! Linear solves with `A = I − γ P_π` and its transpose (SPEC §5): dense LU, sparse LU and
//! restarted GMRES, each reporting its relative residual.

use faer::linalg::solvers::Solve;
use faer::{MatMut, Par};
use rayon::prelude::*;

use crate::model::Pattern;

/// Which linear solver evaluates occupancies and values.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LinearSolver {
    /// Dense LU up to [`DENSE_LIMIT`] states, GMRES above (sparse LU if GMRES fails).
    #[default]
    Auto,
    /// Dense LU (faer), for small models.
    DenseLu,
    /// Sparse LU (faer), reused across solves with the same pattern.
    SparseLu,
    /// Preconditioned GMRES.
    Krylov,
}

/// Largest state count that `auto` solves with dense LU.
pub const DENSE_LIMIT: usize = 2000;

/// Settings of the linear solves.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LinearSettings {
    /// Which solver.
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
    /// `method` did not converge: relative residual `residual` after `iterations` iterations (tolerance `tolerance`).
    NotConverged {
        /// The method.
        method: &'static str,
        /// Iterations run.
        iterations: usize,
        /// The residual reached.
        residual: f64,
        /// The tolerance asked for.
        tolerance: f64,
    },
    #[error("{method} failed: {message}")]
    /// `method` failed: `message`.
    Failed {
        /// The method.
        method: &'static str,
        /// What is wrong.
        message: String,
    },
    #[error("{method}: the solution has a non-finite entry (relative residual {residual:.3e})")]
    /// `method`: the solution has a non-finite entry (relative residual `residual`).
    NonFinite {
        /// The method.
        method: &'static str,
        /// The residual reached.
        residual: f64,
    },
}

/// What a pair of solves did.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct SolveReport {
    /// The solver that was used.
    pub method: &'static str,
    /// GMRES iterations over both solves (0 for direct methods).
    pub iterations: usize,
    /// Relative residual `‖b − A x‖_∞ / ‖b‖_∞` of the occupancy solve (transpose system).
    pub residual_occupancy: f64,
    /// Relative residual of the value solve.
    pub residual_value: f64,
}

/// `A = I − γ P_π` for a kernel over a pattern and a policy. The sparse methods multiply by
/// it straight from the kernel and the policy (each weight `π(a|s) ξ_k` is formed where it is
/// used, in the same operations as a stored copy would be: no kernel-sized array of weights);
/// the dense method builds its matrix from them.
pub(crate) struct PolicyMatrix<'a> {
    pub pattern: &'a Pattern,
    pub kernel: &'a [f64],
    pub pi: &'a [f64],
    pub gamma: f64,
}

/// Rows per rayon task in matrix-vector products; fixed so results do not depend on threads.
pub(crate) const ROW_CHUNK: usize = 4096;

/// Dense matrices with fewer entries than this are built on the calling thread.
const DENSE_PARALLEL_ENTRIES: usize = 1 << 16;

/// Runs `body(first_row, out_chunk)` over `out` in fixed chunks, in parallel when large.
pub(crate) fn for_row_chunks(out: &mut [f64], body: impl Fn(usize, &mut [f64]) + Sync + Send) {
    if out.len() > ROW_CHUNK {
        out.par_chunks_mut(ROW_CHUNK)
            .enumerate()
            .for_each(|(c, o)| body(c * ROW_CHUNK, o));
    } else {
        body(0, out);
    }
}

impl PolicyMatrix<'_> {
    pub fn n(&self) -> usize {
        self.pattern.n_states()
    }

    /// Calls `f(next state, π(a|s) ξ_k)` for state `s`'s entries, in pattern order: the weights
    /// of row `s` of `P_π`, formed where they are used (no kernel-sized array of them).
    #[inline(always)]
    fn row_weights(&self, s: usize, mut f: impl FnMut(usize, f64)) {
        let (ptr, cols, na) = (
            self.pattern.row_ptr(),
            self.pattern.cols(),
            self.pattern.n_actions(),
        );
        for r in s * na..(s + 1) * na {
            let w = self.pi[r];
            for k in ptr[r]..ptr[r + 1] {
                f(cols[k] as usize, w * self.kernel[k]);
            }
        }
    }

    /// `y = x − γ P_π x`: each state's entries summed in pattern order (states in parallel).
    pub fn apply(&self, x: &[f64], y: &mut [f64]) {
        for_row_chunks(y, |s0, out| {
            for (i, yi) in out.iter_mut().enumerate() {
                let s = s0 + i;
                let mut acc = 0.0;
                self.row_weights(s, |c, w| acc += w * x[c]);
                *yi = x[s] - self.gamma * acc;
            }
        });
    }

    /// `y = x − γ P_πᵀ x`: one pass over the entries in pattern order, each added to its next
    /// state's sum, so that every next state sums its entries in increasing source order (the
    /// order of a gather over a transposed pattern) without a transposed copy of the pattern or
    /// of the weights. It runs on one thread: splitting it would change the order of the sums.
    pub fn apply_transpose(&self, x: &[f64], y: &mut [f64]) {
        y.fill(0.0);
        for (s, &xs) in x.iter().enumerate() {
            self.row_weights(s, |c, w| y[c] += w * xs);
        }
        for (yi, &xi) in y.iter_mut().zip(x) {
            *yi = xi - self.gamma * *yi;
        }
    }
}

fn relative_residual(ax: &[f64], b: &[f64]) -> f64 {
    let num = ax
        .iter()
        .zip(b)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    let den = b.iter().map(|v| v.abs()).fold(0.0, f64::max);
    if den > 0.0 {
        num / den
    } else {
        num
    }
}

/// Reusable buffers and the current factorization for the linear solves.
#[derive(Default)]
pub(crate) struct LinearWorkspace {
    /// `B = Aᵀ` column-major before factoring (kept for residuals), and its LU factors.
    dense_a: Vec<f64>,
    dense_lu: Vec<f64>,
    dense_n: usize,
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
    /// Frees GMRES's Krylov vectors (kept between solves otherwise; the next solve allocates
    /// them again, and its results do not depend on them).
    pub fn release_krylov(&mut self) {
        self.gmres = Gmres::default();
    }

    /// Chooses the method for `m` and factors `A` when the method is direct.
    pub fn prepare(
        &mut self,
        m: &PolicyMatrix<'_>,
        settings: &LinearSettings,
    ) -> Result<(), LinearError> {
        let method = Self::choose(settings, m.pattern);
        match method {
            LinearSolver::DenseLu => {
                self.build_dense(m);
                self.factor_dense_lu();
            }
            LinearSolver::Auto => self.build_dense(m),
            LinearSolver::SparseLu => self.factor_sparse(m)?,
            LinearSolver::Krylov => {}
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
            LinearSolver::Auto => {
                // Dense Krylov first (cheap for well-mixing kernels), LU when it stalls.
                let budget = LinearSettings {
                    max_iterations: DENSE_KRYLOV_BUDGET,
                    restart: DENSE_KRYLOV_BUDGET,
                    ..settings.clone()
                };
                let (a, n) = (&self.dense_a, self.dense_n);
                let apply = |v: &[f64], y: &mut [f64]| dense_matvec(a, n, transpose, v, y);
                match self.gmres.solve(&apply, b, x, &budget) {
                    Ok(it) => iterations = it,
                    Err(_) => {
                        self.factor_dense_lu();
                        self.method = Some(LinearSolver::DenseLu);
                        self.solve_dense(transpose, b, x);
                    }
                }
            }
            _ => match self.gmres.solve(
                &|v: &[f64], y: &mut [f64]| {
                    if transpose {
                        m.apply_transpose(v, y)
                    } else {
                        m.apply(v, y)
                    }
                },
                b,
                x,
                settings,
            ) {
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
        if matches!(
            self.method,
            Some(LinearSolver::DenseLu | LinearSolver::Auto)
        ) {
            dense_matvec(&self.dense_a, self.dense_n, transpose, x, &mut self.tmp);
        } else if transpose {
            m.apply_transpose(x, &mut self.tmp);
        } else {
            m.apply(x, &mut self.tmp);
        }
        let residual = relative_residual(&self.tmp, b);
        if !residual.is_finite() || x.iter().any(|v| !v.is_finite()) {
            return Err(LinearError::NonFinite {
                method: name,
                residual,
            });
        }
        if !name.ends_with("gmres") && residual > settings.direct_residual_limit {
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
            Some(LinearSolver::Auto) => "dense-gmres",
            Some(_) => "gmres",
            None => "none",
        }
    }

    /// The method `prepare` will use for a pattern: `auto` works densely up to [`DENSE_LIMIT`]
    /// states unless the rows list fewer than 1/8 of the states (then sparse GMRES, with the
    /// sparse-LU fallback), sparse above.
    pub fn choose(settings: &LinearSettings, pattern: &Pattern) -> LinearSolver {
        let n = pattern.n_states();
        let rows = (n * pattern.n_actions()).max(1);
        let sparse = pattern.nnz() * 8 < rows * n;
        match settings.solver {
            LinearSolver::Auto if n <= DENSE_LIMIT && !sparse => LinearSolver::Auto,
            LinearSolver::Auto => LinearSolver::Krylov,
            other => other,
        }
    }

    fn build_dense(&mut self, m: &PolicyMatrix<'_>) {
        let n = m.n();
        self.dense_n = n;
        self.dense_a.resize(n * n, 0.0);
        self.dense_lu.resize(n * n, 0.0);
        // B = Aᵀ, so that row s of A is the contiguous column s of B; columns in parallel.
        let (ptr, cols, na) = (m.pattern.row_ptr(), m.pattern.cols(), m.pattern.n_actions());
        let (kernel, pi, g) = (m.kernel, m.pi, m.gamma);
        let column = |(s, col): (usize, &mut [f64])| {
            col.fill(0.0);
            for a in 0..na {
                let r = s * na + a;
                let (lo, hi) = (ptr[r], ptr[r + 1]);
                let w = g * pi[r];
                if w == 0.0 {
                    continue;
                }
                if hi - lo == n {
                    // A dense row: next states are 0..n in order.
                    for (c, p) in col.iter_mut().zip(&kernel[lo..hi]) {
                        *c -= w * p;
                    }
                } else {
                    for k in lo..hi {
                        col[cols[k] as usize] -= w * kernel[k];
                    }
                }
            }
            col[s] += 1.0;
        };
        // Small matrices stay on this thread: handing them to the pool costs more than the work.
        if n * (n + na) < DENSE_PARALLEL_ENTRIES {
            self.dense_a.chunks_mut(n).enumerate().for_each(column);
        } else {
            self.dense_a.par_chunks_mut(n).enumerate().for_each(column);
        }
    }

    fn factor_dense_lu(&mut self) {
        use faer::linalg::lu::partial_pivoting::{factor, solve};
        let n = self.dense_n;
        let par = dense_par(n);
        self.dense_lu.copy_from_slice(&self.dense_a);
        self.perm.resize(n, 0);
        self.perm_inv.resize(n, 0);
        if self.mem.is_none() || self.mem_n != n {
            let req = factor::lu_in_place_scratch::<usize, f64>(n, n, par, Default::default())
                .or(solve::solve_in_place_scratch::<usize, f64>(n, 1, par))
                .or(solve::solve_transpose_in_place_scratch::<usize, f64>(
                    n, 1, par,
                ));
            self.mem = Some(faer::dyn_stack::MemBuffer::new(req));
            self.mem_n = n;
        }
        let mem = self.mem.as_mut().expect("allocated above");
        factor::lu_in_place(
            MatMut::from_column_major_slice_mut(&mut self.dense_lu, n, n),
            &mut self.perm,
            &mut self.perm_inv,
            par,
            faer::dyn_stack::MemStack::new(mem),
            Default::default(),
        );
    }

    fn solve_dense(&mut self, transpose: bool, b: &[f64], x: &mut [f64]) {
        use faer::linalg::lu::partial_pivoting::solve;
        let n = self.dense_n;
        let lu = faer::MatRef::from_column_major_slice(&self.dense_lu, n, n);
        let par = dense_par(n);
        // perm and perm_inv were written by lu_in_place as inverse permutations (checked).
        let perm = faer::perm::PermRef::new_checked(&self.perm, &self.perm_inv, n);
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
        let mut trip = Vec::with_capacity(m.pattern.nnz() + n);
        for s in 0..n {
            trip.push(Triplet::new(s, s, 1.0));
            // The weights π(a|s) ξ_k, as the products with `A` form them.
            m.row_weights(s, |c, w| trip.push(Triplet::new(s, c, -m.gamma * w)));
        }
        let fail = |message: String| LinearError::Failed {
            method: "sparse-lu",
            message,
        };
        let a = SparseColMat::<usize, f64>::try_new_from_triplets(n, n, &trip)
            .map_err(|e| fail(format!("{e:?}")))?;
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

/// GMRES iterations a dense `auto` solve tries before it factors.
const DENSE_KRYLOV_BUDGET: usize = 40;

/// `y = A v` (or `Aᵀ v`) from `B = Aᵀ` stored column-major; row blocks in parallel.
fn dense_matvec(b: &[f64], n: usize, transpose: bool, v: &[f64], y: &mut [f64]) {
    if transpose {
        // Aᵀ v = B v: each block of rows of B sums its part of every column.
        const BLOCK: usize = 256;
        let body = |i0: usize, out: &mut [f64]| {
            out.fill(0.0);
            let len = out.len();
            for (s, col) in b.chunks(n).enumerate() {
                let vs = v[s];
                for (o, c) in out.iter_mut().zip(&col[i0..i0 + len]) {
                    *o += c * vs;
                }
            }
        };
        if n > BLOCK {
            y.par_chunks_mut(BLOCK)
                .enumerate()
                .for_each(|(c, o)| body(c * BLOCK, o));
        } else {
            body(0, y);
        }
    } else {
        // (A v)[s] = column s of B dotted with v.
        let body = |(t, col): (&mut f64, &[f64])| *t = col.iter().zip(v).map(|(c, x)| c * x).sum();
        if n > 256 {
            y.par_iter_mut().zip(b.par_chunks(n)).for_each(body);
        } else {
            y.iter_mut().zip(b.chunks(n)).for_each(body);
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
        apply: &dyn Fn(&[f64], &mut [f64]),
        b: &[f64],
        x: &mut [f64],
        s: &LinearSettings,
    ) -> Result<usize, LinearError> {
        let n = b.len();
        let k_max = s.restart.max(1).min(n.max(1));
        // Krylov vectors are allocated as the iteration reaches them (a solve that converges
        // in 19 steps holds 20 of the restart's 41), and kept for the next solve.
        self.basis.resize_with(k_max + 1, Vec::new);
        self.basis.iter_mut().for_each(|v| v.truncate(n));
        self.basis[0].resize(n, 0.0);
        self.h.resize((k_max + 1) * k_max, 0.0);
        self.cs.resize(k_max, 0.0);
        self.sn.resize(k_max, 0.0);
        self.g.resize(k_max + 1, 0.0);
        self.r.resize(n, 0.0);
        self.w.resize(n, 0.0);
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
                tail[0].resize(n, 0.0);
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
