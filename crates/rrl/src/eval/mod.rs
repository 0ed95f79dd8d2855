//! Exact evaluation and Theorem-1 gradients (SPEC §5).
//!
//! `d = (I − γ P_πᵀ)^{-1} ρ`, `λ(s,a) = d(s) π(a|s)`, `r = ∇f(λ)`,
//! `V^r = (I − γ P_π)^{-1} r_π`, `Q^r = r + γ P V^r`. With the normalized convention `λ` and `d`
//! are scaled by `(1 − γ)` before `f`; the gradient formulas then hold verbatim.

pub mod linear;

use std::sync::Arc;

pub use linear::{LinearError, LinearSettings, LinearSolver, SolveReport};

use crate::ambiguity::AmbiguitySet;
use crate::kernel::KernelParameterization;
use crate::model::{Kernel, Mdp, Pattern, TransitionCost};
use crate::policy::{GradientInputs, PolicyParameterization};
use crate::utility::{Shape, Utility, UtilityError};
use linear::{LinearWorkspace, PolicyMatrix};

/// Total mass convention of the occupancy measure (SPEC §1).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OccupancyMode {
    /// Mass `1/(1−γ)`.
    #[default]
    Unnormalized,
    /// Mass 1: `(1−γ)λ`.
    Normalized,
}

impl OccupancyMode {
    /// Factor from the unnormalized occupancy to this convention.
    pub fn scale(self, gamma: f64) -> f64 {
        match self {
            OccupancyMode::Unnormalized => 1.0,
            OccupancyMode::Normalized => 1.0 - gamma,
        }
    }
}

/// Settings of exact evaluation.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvalSettings {
    /// The occupancy convention (mass `1/(1−γ)` or 1).
    pub occupancy: OccupancyMode,
    /// Linear-solve settings.
    pub linear: LinearSettings,
}

/// Why an exact evaluation failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    /// A linear solve failed.
    Linear(#[from] LinearError),
    #[error(transparent)]
    /// The utility is undefined at the occupancy.
    Utility(#[from] UtilityError),
    #[error("{what}: expected {expected} entries, got {got}")]
    /// `what`: expected `expected` entries, got `got`.
    Dimension {
        /// What was wrong in size.
        what: &'static str,
        /// How many were expected.
        expected: usize,
        /// How many were given.
        got: usize,
    },
}

/// The result of one exact evaluation; vectors use the layout `[s * n_actions + a]`.
#[derive(Clone, Debug)]
pub struct Evaluation {
    /// The model's shape.
    pub shape: Shape,
    /// Discount factor γ.
    pub gamma: f64,
    /// `f(λ)`.
    pub objective: f64,
    /// `d(s)` in the chosen convention.
    pub state_occupancy: Vec<f64>,
    /// `λ(s,a)` in the chosen convention.
    pub occupancy: Vec<f64>,
    /// `r = ∇f(λ)`.
    pub pseudo_cost: Vec<f64>,
    /// `V^r(s)`.
    pub v: Vec<f64>,
    /// `Q^r(s,a)`.
    pub q: Vec<f64>,
    /// What the linear solves did (method, iterations, residuals).
    pub report: SolveReport,
    /// `c_ξ(s,a) = Σ_{s'} ξ(s,a,s') c(s,a,s')` of the utility's costs on transitions (part of
    /// `objective` and `pseudo_cost`); empty when it has none.
    pub expected_cost: Vec<f64>,
    /// The utility's costs on transitions over the evaluated pattern; empty when none.
    pub entry_cost: Vec<f64>,
    /// Which pattern and costs `entry_cost` belongs to.
    entry_key: Option<(usize, usize, usize)>,
    /// Whether `f` or `∇f` was taken at `max(λ, δ)` because it is not defined at `λ`
    /// ([`BOUNDARY_FLOOR`]).
    pub floored: bool,
}

impl Evaluation {
    fn new(shape: Shape) -> Self {
        Evaluation {
            shape,
            gamma: 0.0,
            objective: 0.0,
            state_occupancy: vec![0.0; shape.n_states],
            occupancy: vec![0.0; shape.len()],
            pseudo_cost: vec![0.0; shape.len()],
            v: vec![0.0; shape.n_states],
            q: vec![0.0; shape.len()],
            report: SolveReport {
                method: "none",
                iterations: 0,
                residual_occupancy: 0.0,
                residual_value: 0.0,
            },
            expected_cost: Vec::new(),
            entry_cost: Vec::new(),
            entry_key: None,
            floored: false,
        }
    }

    /// The inputs of policy gradients.
    pub fn gradient_inputs(&self) -> GradientInputs<'_> {
        GradientInputs {
            occupancy: &self.occupancy,
            state_occupancy: &self.state_occupancy,
            q: &self.q,
            v: &self.v,
        }
    }

    /// Entrywise direct kernel gradient `γ λ(s,a) V^r(s')` over `kernel`'s pattern, plus
    /// `λ(s,a) c(s,a,s')` where the utility has costs on transitions (SPEC §1).
    pub fn direct_kernel_gradient(&self, p: &Pattern, out: &mut [f64]) {
        let (ns, ptr, cols) = (self.shape.n_states, p.row_ptr(), p.cols());
        let rows = self.shape.len();
        let pieces = crate::model::row_pieces(out, ptr, rows, 64);
        let (v, occ, g) = (&self.v, &self.occupancy, self.gamma);
        let ec = &self.entry_cost[..];
        let piece = |(r0, r1, o): (usize, usize, &mut [f64])| {
            let base = ptr[r0];
            for r in r0..r1 {
                let w = g * occ[r];
                let (lo, hi) = (ptr[r], ptr[r + 1]);
                if hi - lo == ns {
                    for (x, vv) in o[lo - base..hi - base].iter_mut().zip(v) {
                        *x = w * vv;
                    }
                } else {
                    for k in lo..hi {
                        o[k - base] = w * v[cols[k] as usize];
                    }
                }
                if !ec.is_empty() {
                    for k in lo..hi {
                        o[k - base] += occ[r] * ec[k];
                    }
                }
            }
        };
        // One piece stays on this thread: handing it to the pool costs more than the work.
        if pieces.len() > 1 {
            use rayon::prelude::*;
            pieces.into_par_iter().for_each(piece);
        } else {
            pieces.into_iter().for_each(piece);
        }
    }
}

/// Reusable workspace for exact evaluations: call it thousands of times without allocating.
pub struct Evaluator {
    settings: EvalSettings,
    rhs: Vec<f64>,
    d: Vec<f64>,
    linear: LinearWorkspace,
    eval: Evaluation,
    /// `max(λ, δ)` for [`Self::evaluate_floored`].
    floored: Vec<f64>,
}

impl Evaluator {
    /// An evaluator for models of `shape`.
    pub fn new(shape: Shape, settings: EvalSettings) -> Self {
        Evaluator {
            settings,
            rhs: vec![0.0; shape.n_states],
            d: vec![0.0; shape.n_states],
            linear: LinearWorkspace::default(),
            eval: Evaluation::new(shape),
            floored: Vec::new(),
        }
    }

    /// Frees the linear solver's Krylov vectors (up to `restart + 1` state-length vectors),
    /// keeping [`Self::last`]. Results do not depend on it.
    pub fn release_krylov(&mut self) {
        self.linear.release_krylov();
    }

    /// Frees what is kept for the next evaluation: the linear solver's Krylov vectors (up to
    /// `restart + 1` state-length vectors) and the last evaluation's arrays (occupancy,
    /// pseudo-cost, values, `Q`: [`Self::last`] is empty until the next evaluation, which
    /// allocates them again). Results do not depend on it.
    pub fn release(&mut self) {
        self.linear.release_krylov();
        let e = &mut self.eval;
        for buf in [
            &mut e.state_occupancy,
            &mut e.occupancy,
            &mut e.pseudo_cost,
            &mut e.v,
            &mut e.q,
            &mut e.expected_cost,
        ] {
            *buf = Vec::new();
        }
    }

    /// The settings.
    pub fn settings(&self) -> &EvalSettings {
        &self.settings
    }

    /// The last evaluation.
    pub fn last(&self) -> &Evaluation {
        &self.eval
    }

    /// Evaluates policy `pi` (`π(a|s)`) under `kernel`: occupancy, `f`, `r`, `V^r`, `Q^r`.
    pub fn evaluate(
        &mut self,
        gamma: f64,
        initial: &[f64],
        kernel: &Kernel,
        pi: &[f64],
        utility: &dyn Utility,
    ) -> Result<&Evaluation, EvalError> {
        self.evaluate_on(
            gamma,
            initial,
            kernel.pattern(),
            kernel.values(),
            pi,
            utility,
        )
    }

    /// The occupancy `λ(s,a)` of `pi` under `kernel` alone (one solve with `Aᵀ`; the
    /// weights for solves with `A` are not built): what [`Self::evaluate`] reports as
    /// `occupancy`, bit for bit.
    pub fn occupancy(
        &mut self,
        gamma: f64,
        initial: &[f64],
        kernel: &Kernel,
        pi: &[f64],
    ) -> Result<Vec<f64>, EvalError> {
        let (p, vals) = (kernel.pattern(), kernel.values());
        let shape = self.eval.shape;
        let (ns, na) = (shape.n_states, shape.n_actions);
        self.check(p, vals, initial, pi)?;
        let m = PolicyMatrix {
            pattern: p,
            kernel: vals,
            pi,
            gamma,
        };
        let scale = self.settings.occupancy.scale(gamma);
        self.linear.prepare(&m, &self.settings.linear)?;
        self.linear
            .solve(&m, &self.settings.linear, true, initial, &mut self.d)?;
        let mut occ = vec![0.0; shape.len()];
        for s in 0..ns {
            let d = scale * self.d[s];
            for a in 0..na {
                occ[s * na + a] = d * pi[s * na + a];
            }
        }
        Ok(occ)
    }

    /// `f(λ)` and `λ` of `pi` under `kernel`: what [`Self::evaluate`] reports as `objective`
    /// and `occupancy`, bit for bit (the same floor), with one linear solve instead of two
    /// (no values of the pseudo-cost) and no pseudo-cost or `Q` arrays.
    pub fn objective(
        &mut self,
        gamma: f64,
        initial: &[f64],
        kernel: &Kernel,
        pi: &[f64],
        utility: &dyn Utility,
    ) -> Result<(f64, Vec<f64>), EvalError> {
        let shape = self.eval.shape;
        let occ = self.occupancy(gamma, initial, kernel, pi)?;
        let delta = BOUNDARY_FLOOR * self.settings.occupancy.scale(gamma) / (1.0 - gamma);
        let (mut objective, _) = floored_value(
            utility,
            shape,
            &occ,
            BOUNDARY_FLOOR,
            delta,
            &mut self.floored,
        )?;
        if let Some(tc) = utility.transition_cost() {
            let p = kernel.pattern();
            let mut expected = vec![0.0; shape.len()];
            TransitionCost::expected(p, &tc.on_pattern(p), kernel.values(), &mut expected);
            for (c, l) in expected.iter().zip(&occ) {
                objective += c * l;
            }
        }
        if !objective.is_finite() {
            return Err(EvalError::Utility(UtilityError::Invalid {
                utility: utility.name(),
                message: format!("f(λ) = {objective} is not finite"),
            }));
        }
        Ok((objective, occ))
    }

    fn check(
        &self,
        p: &Pattern,
        vals: &[f64],
        initial: &[f64],
        pi: &[f64],
    ) -> Result<(), EvalError> {
        let shape = self.eval.shape;
        let dims = [
            ("kernel states", shape.n_states, p.n_states()),
            ("kernel actions", shape.n_actions, p.n_actions()),
            ("initial distribution", shape.n_states, initial.len()),
            ("policy", shape.len(), pi.len()),
            ("kernel values", p.nnz(), vals.len()),
        ];
        for (what, expected, got) in dims {
            if expected != got {
                return Err(EvalError::Dimension {
                    what,
                    expected,
                    got,
                });
            }
        }
        Ok(())
    }

    /// [`Self::evaluate`] for kernel values over a pattern (no copy into a [`Kernel`]).
    pub fn evaluate_on(
        &mut self,
        gamma: f64,
        initial: &[f64],
        p: &Pattern,
        vals: &[f64],
        pi: &[f64],
        utility: &dyn Utility,
    ) -> Result<&Evaluation, EvalError> {
        self.evaluate_floored(gamma, initial, p, vals, pi, utility, BOUNDARY_FLOOR)
    }

    /// [`Self::evaluate_on`] where `f` or `r = ∇f`, if not defined at `λ` (a logarithm of a
    /// zero mass: an unreachable state, or one a kernel estimated from samples never
    /// reaches), is taken at `max(λ, δ)`, `δ = floor ×` the total mass (SPEC §4); `floor = 0`
    /// reports the domain error instead. Where both are defined at `λ` the result is exact.
    #[allow(clippy::too_many_arguments)]
    pub fn evaluate_floored(
        &mut self,
        gamma: f64,
        initial: &[f64],
        p: &Pattern,
        vals: &[f64],
        pi: &[f64],
        utility: &dyn Utility,
        floor: f64,
    ) -> Result<&Evaluation, EvalError> {
        self.evaluate_parts(gamma, initial, p, vals, pi, utility, floor, true)
    }

    /// What a linearization of `f` at `λ_{π,ξ}` needs: `f`, `λ` and `r = ∇f` (plus the
    /// expected costs on transitions), the same bits as [`Self::evaluate`]'s, from the
    /// occupancy solve alone; [`Self::last`]'s `v` and `Q` are left empty.
    pub fn linearize(
        &mut self,
        gamma: f64,
        initial: &[f64],
        kernel: &Kernel,
        pi: &[f64],
        utility: &dyn Utility,
    ) -> Result<&Evaluation, EvalError> {
        let (p, vals) = (kernel.pattern(), kernel.values());
        self.evaluate_parts(gamma, initial, p, vals, pi, utility, BOUNDARY_FLOOR, false)
    }

    /// [`Self::evaluate_floored`], the value solve (`v`, `Q`) only if `values`.
    #[allow(clippy::too_many_arguments)]
    fn evaluate_parts(
        &mut self,
        gamma: f64,
        initial: &[f64],
        p: &Pattern,
        vals: &[f64],
        pi: &[f64],
        utility: &dyn Utility,
        floor: f64,
        values: bool,
    ) -> Result<&Evaluation, EvalError> {
        let shape = self.eval.shape;
        let (ns, na) = (shape.n_states, shape.n_actions);
        self.check(p, vals, initial, pi)?;
        let m = PolicyMatrix {
            pattern: p,
            kernel: vals,
            pi,
            gamma,
        };
        let scale = self.settings.occupancy.scale(gamma);
        let e = &mut self.eval;
        e.gamma = gamma;
        // Sized again after [`Self::release`] (every entry is written below; `Q` only once
        // the linear solves are done, so that it is not held beside their Krylov vectors).
        for (buf, n) in [
            (&mut e.state_occupancy, ns),
            (&mut e.occupancy, shape.len()),
            (&mut e.pseudo_cost, shape.len()),
            (&mut e.v, if values { ns } else { 0 }),
        ] {
            buf.resize(n, 0.0);
        }
        self.linear.prepare(&m, &self.settings.linear)?;
        let (it_d, res_d) =
            self.linear
                .solve(&m, &self.settings.linear, true, initial, &mut self.d)?;
        for s in 0..ns {
            e.state_occupancy[s] = scale * self.d[s];
            for a in 0..na {
                e.occupancy[s * na + a] = e.state_occupancy[s] * pi[s * na + a];
            }
        }
        let delta = floor * scale / (1.0 - gamma);
        (e.objective, e.floored) = floored_value(
            utility,
            shape,
            &e.occupancy,
            floor,
            delta,
            &mut self.floored,
        )?;
        match utility.pseudo_cost(shape, &e.occupancy, &mut e.pseudo_cost) {
            Ok(()) => {}
            Err(UtilityError::Domain { .. }) if floor > 0.0 => {
                fill_floored(&mut self.floored, &e.occupancy, delta);
                e.floored = true;
                utility.pseudo_cost(shape, &self.floored, &mut e.pseudo_cost)?;
            }
            Err(err) => return Err(err.into()),
        }
        match utility.transition_cost() {
            Some(tc) => {
                // The costs over this pattern, kept while pattern and costs stay the same.
                let key = (
                    p as *const Pattern as usize,
                    p.nnz(),
                    tc.values().as_ptr() as usize,
                );
                if e.entry_key != Some(key) {
                    e.entry_cost = tc.on_pattern(p);
                    e.entry_key = Some(key);
                }
                e.expected_cost.resize(shape.len(), 0.0);
                TransitionCost::expected(p, &e.entry_cost, vals, &mut e.expected_cost);
                for i in 0..shape.len() {
                    e.objective += e.expected_cost[i] * e.occupancy[i];
                    e.pseudo_cost[i] += e.expected_cost[i];
                }
            }
            None => {
                e.expected_cost.clear();
                e.entry_cost.clear();
                e.entry_key = None;
            }
        }
        if !values {
            e.v = Vec::new();
            e.q = Vec::new();
            e.report = SolveReport {
                method: self.linear.method_name(),
                iterations: it_d,
                residual_occupancy: res_d,
                residual_value: 0.0,
            };
            return finite(utility, &self.eval);
        }
        for s in 0..ns {
            self.rhs[s] = (0..na)
                .map(|a| pi[s * na + a] * e.pseudo_cost[s * na + a])
                .sum();
        }
        let (it_v, res_v) =
            self.linear
                .solve(&m, &self.settings.linear, false, &self.rhs, &mut e.v)?;
        e.report = SolveReport {
            method: self.linear.method_name(),
            iterations: it_d + it_v,
            residual_occupancy: res_d,
            residual_value: res_v,
        };
        e.q.resize(shape.len(), 0.0);
        let (v, r) = (&e.v, &e.pseudo_cost);
        linear::for_row_chunks(&mut e.q, |r0, out| {
            for (i, qi) in out.iter_mut().enumerate() {
                let k = p.row_ptr()[r0 + i]..p.row_ptr()[r0 + i + 1];
                let acc: f64 = if k.len() == ns {
                    vals[k].iter().zip(v).map(|(a, b)| a * b).sum()
                } else {
                    k.map(|k| vals[k] * v[p.cols()[k] as usize]).sum()
                };
                *qi = r[r0 + i] + gamma * acc;
            }
        });
        finite(utility, &self.eval)
    }
}

/// The evaluation, or the error that its `f(λ)` is not finite.
fn finite<'e>(utility: &dyn Utility, e: &'e Evaluation) -> Result<&'e Evaluation, EvalError> {
    if !e.objective.is_finite() {
        return Err(EvalError::Utility(UtilityError::Invalid {
            utility: utility.name(),
            message: format!("f(λ) = {} is not finite", e.objective),
        }));
    }
    Ok(e)
}

/// `f(λ)`, or `f(max(λ, δ))` (and `true`) where `f` is not defined at `λ` and `floor > 0`.
fn floored_value(
    utility: &dyn Utility,
    shape: Shape,
    occ: &[f64],
    floor: f64,
    delta: f64,
    floored: &mut Vec<f64>,
) -> Result<(f64, bool), EvalError> {
    match utility.value(shape, occ) {
        Ok(v) => Ok((v, false)),
        Err(UtilityError::Domain { .. }) if floor > 0.0 => {
            fill_floored(floored, occ, delta);
            Ok((utility.value(shape, floored)?, true))
        }
        Err(err) => Err(err.into()),
    }
}

/// `buf = max(occ, δ)` entry by entry.
fn fill_floored(buf: &mut Vec<f64>, occ: &[f64], delta: f64) {
    buf.clear();
    buf.extend(occ.iter().map(|&x| x.max(delta)));
}

/// The floor `δ` (a fraction of the total mass, SPEC §4's default) at which exact evaluations
/// take `f` or `∇f` when `λ` is at the boundary of their domain (a log of an unreachable
/// state's zero mass): [`Evaluation::floored`] says when it happened.
pub const BOUNDARY_FLOOR: f64 = 1e-8;

/// A differentiable problem `F(θ, ξ) = f(λ_{θ,ξ})`: model data, utility and parameterizations.
#[derive(Clone)]
pub struct Problem {
    /// Discount factor γ.
    pub gamma: f64,
    /// The initial distribution ρ.
    pub initial: Vec<f64>,
    /// The utility `f`.
    pub utility: Arc<dyn Utility>,
    /// The policy parameterization.
    pub policy: Arc<dyn PolicyParameterization>,
    /// The kernel parameterization.
    pub kernel: Arc<dyn KernelParameterization>,
    /// Exact-evaluation settings.
    pub settings: EvalSettings,
}

/// Buffers for [`Problem`] evaluations.
pub struct ProblemWorkspace {
    /// The evaluator (exact occupancies and gradients).
    pub evaluator: Evaluator,
    pi: Vec<f64>,
    kernel_values: Vec<f64>,
    direct: Vec<f64>,
}

impl Problem {
    /// A problem on `mdp`'s discount and initial distribution.
    pub fn new(
        mdp: &Mdp,
        utility: Arc<dyn Utility>,
        policy: Arc<dyn PolicyParameterization>,
        kernel: Arc<dyn KernelParameterization>,
        settings: EvalSettings,
    ) -> Self {
        Problem {
            gamma: mdp.gamma(),
            initial: mdp.initial().to_vec(),
            utility,
            policy,
            kernel,
            settings,
        }
    }

    /// The shape `(S, A)`.
    pub fn shape(&self) -> Shape {
        self.policy.shape()
    }

    /// Scratch space for repeated gradients.
    pub fn workspace(&self) -> ProblemWorkspace {
        let pattern = self.kernel.pattern().clone();
        let direct = self.kernel.direct_values(&[]).is_some();
        ProblemWorkspace {
            evaluator: Evaluator::new(self.shape(), self.settings.clone()),
            pi: vec![0.0; self.shape().len()],
            kernel_values: vec![0.0; if direct { 0 } else { pattern.nnz() }],
            direct: vec![0.0; if direct { 0 } else { pattern.nnz() }],
        }
    }

    /// Evaluates at `(θ, ξ)`.
    pub fn evaluate<'w>(
        &self,
        ws: &'w mut ProblemWorkspace,
        theta: &[f64],
        xi: &[f64],
    ) -> Result<&'w Evaluation, EvalError> {
        self.policy.policy(theta, &mut ws.pi);
        let values = match self.kernel.direct_values(xi) {
            Some(v) => v,
            None => {
                self.kernel.kernel_values(xi, &mut ws.kernel_values);
                &ws.kernel_values
            }
        };
        ws.evaluator.evaluate_on(
            self.gamma,
            &self.initial,
            self.kernel.pattern(),
            values,
            &ws.pi,
            self.utility.as_ref(),
        )
    }

    /// `F(θ, ξ)`.
    pub fn objective(
        &self,
        ws: &mut ProblemWorkspace,
        theta: &[f64],
        xi: &[f64],
    ) -> Result<f64, EvalError> {
        Ok(self.evaluate(ws, theta, xi)?.objective)
    }

    /// `F`, `∇_θ F` and `∇_ξ F` (Theorem 1), written into the caller's buffers.
    pub fn gradients_into(
        &self,
        ws: &mut ProblemWorkspace,
        theta: &[f64],
        xi: &[f64],
        g_theta: &mut [f64],
        g_xi: &mut [f64],
    ) -> Result<f64, EvalError> {
        self.evaluate(ws, theta, xi)?;
        Ok(self.gradients_of_last(ws, theta, xi, g_theta, g_xi))
    }

    /// Theorem 1 at `π_θ` and the kernel values `kernel` (over the kernel
    /// parameterization's pattern) in place of `ξ`'s own, with `f` taken at `max(λ, δ)`
    /// (`floor`, as in [`Evaluator::evaluate_floored`]); the kernel gradient goes through the
    /// parameterization's chain rule at `ξ`. This is the plug-in of the `model-based`
    /// estimator (SPEC §6), with `kernel` a kernel estimated from sampled transitions.
    #[allow(clippy::too_many_arguments)]
    pub fn gradients_at_kernel(
        &self,
        ws: &mut ProblemWorkspace,
        theta: &[f64],
        xi: &[f64],
        kernel: &[f64],
        floor: f64,
        g_theta: &mut [f64],
        g_xi: &mut [f64],
    ) -> Result<f64, EvalError> {
        self.policy.policy(theta, &mut ws.pi);
        ws.evaluator.evaluate_floored(
            self.gamma,
            &self.initial,
            self.kernel.pattern(),
            kernel,
            &ws.pi,
            self.utility.as_ref(),
            floor,
        )?;
        Ok(self.gradients_of_last(ws, theta, xi, g_theta, g_xi))
    }

    /// The gradients of the evaluation `ws` holds (at `π_θ`), the kernel's by the chain rule
    /// at `ξ`; returns its `F`.
    fn gradients_of_last(
        &self,
        ws: &mut ProblemWorkspace,
        theta: &[f64],
        xi: &[f64],
        g_theta: &mut [f64],
        g_xi: &mut [f64],
    ) -> f64 {
        let e = ws.evaluator.last();
        self.policy
            .gradient(theta, &ws.pi, e.gradient_inputs(), g_theta);
        if self.kernel.direct_values(xi).is_some() {
            // Direct kernel: the entrywise gradient is the answer.
            e.direct_kernel_gradient(self.kernel.pattern(), g_xi);
        } else {
            e.direct_kernel_gradient(self.kernel.pattern(), &mut ws.direct);
            self.kernel.gradient(xi, &ws.direct, g_xi);
        }
        e.objective
    }

    /// The current policy `π_θ` (after [`Self::evaluate`]).
    pub fn policy_of(&self, theta: &[f64]) -> Vec<f64> {
        let mut pi = vec![0.0; self.shape().len()];
        self.policy.policy(theta, &mut pi);
        pi
    }
}

/// `G_θ = (θ − Proj_Θ(θ − b ∇_θ F)) / b` (SPEC §5).
pub fn gradient_mapping_theta(
    policy: &dyn PolicyParameterization,
    theta: &[f64],
    grad: &[f64],
    b: f64,
) -> Vec<f64> {
    let mut y: Vec<f64> = theta.iter().zip(grad).map(|(t, g)| t - b * g).collect();
    policy.project(&mut y);
    theta.iter().zip(&y).map(|(t, p)| (t - p) / b).collect()
}

/// `G_ξ = (Proj_Ξ(ξ + a ∇_ξ F) − ξ) / a` (SPEC §5).
pub fn gradient_mapping_xi(set: &dyn AmbiguitySet, xi: &[f64], grad: &[f64], a: f64) -> Vec<f64> {
    let mut y: Vec<f64> = xi.iter().zip(grad).map(|(x, g)| x + a * g).collect();
    set.project(&mut y);
    y.iter().zip(xi).map(|(p, x)| (p - x) / a).collect()
}

/// Euclidean norm.
pub fn norm(x: &[f64]) -> f64 {
    x.iter().map(|v| v * v).sum::<f64>().sqrt()
}
