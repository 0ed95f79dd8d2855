//! A tiny front end to clarabel (test-only): the independent solver the oracles and
//! projections are checked against.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
    SupportedConeT::{ExponentialConeT, NonnegativeConeT, SecondOrderConeT, ZeroConeT},
};

pub type Terms = Vec<(usize, f64)>;

/// `min ½ Σ p_i x_i² + qᵀx` subject to rows `b − A x ∈ K`.
#[derive(Default)]
pub struct Conic {
    pub n: usize,
    pub p_diag: Vec<f64>,
    pub q: Vec<f64>,
    rows: Vec<(Terms, f64)>,
    cones: Vec<SupportedConeT<f64>>,
}

impl Conic {
    pub fn new(n: usize) -> Self {
        Conic {
            n,
            p_diag: vec![0.0; n],
            q: vec![0.0; n],
            ..Conic::default()
        }
    }
    pub fn var(&mut self) -> usize {
        self.n += 1;
        self.p_diag.push(0.0);
        self.q.push(0.0);
        self.n - 1
    }
    /// `Σ terms = rhs`.
    pub fn eq(&mut self, terms: Terms, rhs: f64) {
        self.rows.push((terms, rhs));
        self.cones.push(ZeroConeT(1));
    }
    /// `Σ terms ≤ rhs`.
    pub fn le(&mut self, terms: Terms, rhs: f64) {
        self.rows.push((terms, rhs));
        self.cones.push(NonnegativeConeT(1));
    }
    /// `(b_0 − A_0 x, b_1 − A_1 x, ...)` in the second-order cone.
    pub fn soc(&mut self, rows: Vec<(Terms, f64)>) {
        self.cones.push(SecondOrderConeT(rows.len()));
        self.rows.extend(rows);
    }
    /// `(u, y, z) = b − A x` with `y e^{u/y} ≤ z`.
    pub fn exp(&mut self, rows: [(Terms, f64); 3]) {
        self.cones.push(ExponentialConeT());
        self.rows.extend(rows);
    }
    /// Solves; panics unless clarabel reports `Solved`. Returns `x` and the objective.
    pub fn solve(self) -> (Vec<f64>, f64) {
        let m = self.rows.len();
        let (mut ii, mut jj, mut vv) = (Vec::new(), Vec::new(), Vec::new());
        let mut b = Vec::with_capacity(m);
        for (r, (terms, rhs)) in self.rows.iter().enumerate() {
            for &(j, v) in terms {
                ii.push(r);
                jj.push(j);
                vv.push(v);
            }
            b.push(*rhs);
        }
        let a = CscMatrix::new_from_triplets(m, self.n, ii, jj, vv);
        let idx: Vec<usize> = (0..self.n).filter(|&i| self.p_diag[i] != 0.0).collect();
        let pv: Vec<f64> = idx.iter().map(|&i| self.p_diag[i]).collect();
        let p = CscMatrix::new_from_triplets(self.n, self.n, idx.clone(), idx, pv);
        let settings = DefaultSettings {
            verbose: false,
            tol_gap_abs: 1e-11,
            tol_gap_rel: 1e-11,
            tol_feas: 1e-11,
            max_iter: 500,
            ..DefaultSettings::default()
        };
        let mut solver = DefaultSolver::new(&p, &self.q, &a, &b, &self.cones, settings).unwrap();
        solver.solve();
        let st = solver.solution.status;
        assert!(
            matches!(st, SolverStatus::Solved | SolverStatus::AlmostSolved),
            "clarabel: {st:?}"
        );
        (solver.solution.x.clone(), solver.solution.obj_val)
    }
}
