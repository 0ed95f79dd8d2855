//! Algorithm 2 (SPEC §8) and the double-loop robust policy gradient, both with exact gradients
//! and the robust-evaluation oracle of SPEC §9.
//!
//! Algorithm 2, as SPEC §8 reads it: `θ_{k+1}` minimizes over `Θ ∩ {‖θ − θ_k‖ ≤ β_k}` the worst
//! case over mixtures `q` of candidate kernels of the linearization
//! `F(θ_k, ξ_j) + ⟨∇_θ F(θ_k, ξ_j), θ − θ_k⟩ + (σ_k/2)‖θ − θ_k‖²`. For fixed `q` the minimizer
//! is the projection of `θ_k − Σ_j q_j ∇_θ F_j / σ_k` onto `Θ ∩ ball` (exact), and
//! `A_k(q)` is concave with gradient `F_j + ⟨∇_θ F_j, θ(q) − θ_k⟩` (Danskin), maximized by
//! projected ascent over the simplex to the accuracy `ε_k` (its Frank-Wolfe gap). Candidates are
//! the worst kernels robust evaluation finds for the iterates. Schedules: `β_k = β/(k+2)`,
//! `σ_k = σ/(k+2)`, `ε_k = ε/(k+2)` (SPEC's simplified forms). Direct policies only.
//!
//! The double loop: `θ_{k+1} = Proj_Θ(θ_k − η_k ∇_θ F(θ_k, ξ*(θ_k)))` with `ξ*` the worst kernel
//! robust evaluation finds, `η_k` found by backtracking on the worst case `Φ` from a long step
//! (1024 times the last accepted one, long enough to reach a vertex). It is a local method on a nonsmooth `Φ`: where no
//! step along the gradient at the worst kernel decreases `Φ` (a kink, typical at randomized
//! s-rectangular optima) it stops with status `stalled`, and a certificate shows the gap.

use std::sync::Arc;
use std::time::Instant;

use super::{IterRecord, SolveError, Solver, Status};
use crate::ambiguity::{project_simplices_ball, simplex, RectangularSet};
use crate::eval::{gradient_mapping_theta, norm, Problem, ProblemWorkspace};
use crate::kernel::DirectKernel;
use crate::model::{Kernel, Mdp};
use crate::policy::PolicyParameterization;
use crate::robust::{robust_evaluate, RobustEvalSettings};
use crate::utility::Utility;

/// Double loop: steps without a 1e-12 relative decrease of `Φ` before it reports a stall.
const STALL_AFTER: usize = 50;

/// Candidates kept besides those the mixture uses.
const KEEP_RECENT: usize = 10;

/// Settings of Algorithm 2.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Algorithm2Settings {
    /// Outer iterations (default 5000); the run ends `finished` after them, `converged`
    /// earlier if a step moves `θ` by at most `tolerance` or the certified gap falls to `gap`.
    pub k: usize,
    /// Trust-region scale `β` (`β_k = β/(k+2)`), default 2.
    pub beta: f64,
    /// Proximal scale `σ` (`σ_k = σ/(k+2)`), relative to `‖∇_θ F‖` at the start; default 1e-3.
    pub sigma: f64,
    /// Inner accuracy scale `ε` (`ε_k = ε/(k+2)`), relative to `|F|`; default 1e-9.
    pub epsilon: f64,
    /// Projected-ascent steps on `q` per outer iteration at most (default 300; the step adapts:
    /// ×1.5 after an ascent, ×0.5 after a failed trial).
    pub inner_iterations: usize,
    /// Stop when an iteration moves `θ` by at most this (sup norm), default 1e-13.
    pub tolerance: f64,
    /// Stop when the certified gap is at most this (default 1e-6; 0 turns the check off): the
    /// best worst case found less the best lower bound `min_π f(λ_{π,ξ})` over the kernels
    /// checked so far (weak duality: each bounds the min-max from below).
    pub gap: f64,
    /// Iterations between gap checks (default 10); each certifies the best iterate as `rrl
    /// certify` does (exact MDP solves for a linear utility, conic programs otherwise).
    pub gap_every: usize,
    /// Settings of the robust evaluations.
    pub evaluation: RobustEvalSettings,
}

impl Default for Algorithm2Settings {
    fn default() -> Self {
        Algorithm2Settings {
            k: 5000,
            beta: 2.0,
            sigma: 1.0,
            epsilon: 1e-9,
            inner_iterations: 300,
            tolerance: 1e-13,
            gap: 1e-6,
            gap_every: 10,
            evaluation: RobustEvalSettings::default(),
        }
    }
}

/// Settings of the double loop.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DoubleLoopSettings {
    /// Outer iterations at most (default 5000).
    pub k: usize,
    /// First step, relative to `1/‖∇_θ F‖∞` at the start (default 1).
    pub step: f64,
    /// Converged when the projected gradient step of the first size moves `θ` by at most this
    /// (sup norm), default 1e-13.
    pub tolerance: f64,
    /// Also converged when the gradient mapping `‖G_θ‖` at the worst kernel falls to this
    /// fraction of its value at the start (default 1e-8): where `Φ` is smooth its error then
    /// is of the order of the square, far below what its evaluation resolves.
    pub stationarity: f64,
    /// Settings of the robust evaluations.
    pub evaluation: RobustEvalSettings,
}

impl Default for DoubleLoopSettings {
    fn default() -> Self {
        DoubleLoopSettings {
            k: 5000,
            step: 1.0,
            tolerance: 1e-13,
            stationarity: 1e-8,
            evaluation: RobustEvalSettings::default(),
        }
    }
}

/// What Algorithm 2 and the double loop return.
#[derive(Clone, Debug)]
pub struct GlobalResult {
    /// How the run ended.
    pub status: Status,
    /// The best iterate found (by its worst case).
    pub theta: Vec<f64>,
    /// `π[s·A + a]` of the best iterate.
    pub policy: Vec<f64>,
    /// `Φ(π)` of the returned policy and its worst kernel.
    pub worst_case: f64,
    /// The worst kernel for the returned policy.
    pub kernel: Kernel,
    /// Every kernel robust evaluation returned (Algorithm 2's candidates).
    pub candidates: Vec<Vec<f64>>,
    /// Outer iterations run.
    pub iterations: usize,
    /// Seconds it ran.
    pub seconds: f64,
    /// Steps shortened to keep the iterate where the utility is defined (strictly inside the
    /// simplex where it takes logarithms).
    pub interior_steps: usize,
    /// Why the run failed (status `failed`).
    pub failure: Option<String>,
    /// Algorithm 2's last certified gap (the best worst case less the best lower bound over
    /// the kernels it checked), if it checked one.
    pub gap: Option<f64>,
}

/// State shared by both methods.
struct Core<'a> {
    mdp: &'a Mdp,
    set: &'a dyn RectangularSet,
    utility: &'a dyn Utility,
    policy: Arc<dyn PolicyParameterization>,
    problem: Problem,
    ws: ProblemWorkspace,
    eval: RobustEvalSettings,
    theta: Vec<f64>,
    phi: f64,
    kernel: Kernel,
    best: (f64, Vec<f64>, Kernel),
    candidates: Vec<Vec<f64>>,
    k: usize,
    moved: f64,
    interior_steps: usize,
    failure: Option<String>,
    /// Algorithm 2's last certified gap, where it checks one.
    gap: Option<f64>,
}

impl<'a> Core<'a> {
    fn new(
        mdp: &'a Mdp,
        set: &'a dyn RectangularSet,
        utility: Arc<dyn Utility>,
        utility_ref: &'a dyn Utility,
        policy: Arc<dyn PolicyParameterization>,
        eval: RobustEvalSettings,
    ) -> Self {
        let problem = Problem::new(
            mdp,
            utility,
            policy.clone(),
            Arc::new(DirectKernel::new(set.pattern().clone())),
            eval.eval.clone(),
        );
        let ws = problem.workspace();
        let theta = policy.uniform();
        let kernel = set.nominal().clone();
        Core {
            mdp,
            set,
            utility: utility_ref,
            policy,
            problem,
            ws,
            eval,
            theta: theta.clone(),
            phi: f64::INFINITY,
            kernel: kernel.clone(),
            best: (f64::INFINITY, theta, kernel),
            candidates: Vec::new(),
            k: 0,
            moved: f64::INFINITY,
            interior_steps: 0,
            failure: None,
            gap: None,
        }
    }

    /// Starts from `θ` instead of the uniform policy.
    fn start_at(&mut self, theta: Vec<f64>) {
        self.best.1 = theta.clone();
        self.theta = theta;
    }

    /// Robust evaluation of a step from the current iterate towards `theta`: where the
    /// utility is undefined at `theta` (e.g. a logarithm at a policy entry of 0), the step is
    /// halved until it is defined, which keeps the iterates strictly inside the simplex (the
    /// current iterate is). Returns the point taken with its `Φ` and worst kernel.
    fn evaluate_step(
        &mut self,
        mut theta: Vec<f64>,
    ) -> Result<(Vec<f64>, f64, Kernel), SolveError> {
        let mut shortened = false;
        for _ in 0..60 {
            match self.evaluate(&theta) {
                Ok((phi, kernel)) => {
                    self.interior_steps += usize::from(shortened);
                    return Ok((theta, phi, kernel));
                }
                Err(e) if is_domain(&e) => {
                    shortened = true;
                    for (t, c) in theta.iter_mut().zip(&self.theta) {
                        *t = 0.5 * (*t + c);
                    }
                }
                Err(e) => return Err(e),
            }
        }
        self.evaluate(&theta)
            .map(|(phi, kernel)| (theta, phi, kernel))
    }

    /// Robust evaluation of `θ`: `Φ`, and its worst kernel joins the candidates.
    fn evaluate(&mut self, theta: &[f64]) -> Result<(f64, Kernel), SolveError> {
        let pi = self.problem.policy_of(theta);
        let ev = robust_evaluate(self.mdp, self.set, self.utility, &pi, &self.eval)?;
        let x = ev.kernel.values();
        if !self
            .candidates
            .iter()
            .any(|c| c.iter().zip(x).all(|(a, b)| (a - b).abs() <= 1e-12))
        {
            self.candidates.push(x.to_vec());
        }
        Ok((ev.value, ev.kernel))
    }

    fn accept(&mut self, theta: Vec<f64>, phi: f64, kernel: Kernel) {
        self.moved = theta
            .iter()
            .zip(&self.theta)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        self.theta = theta;
        self.phi = phi;
        self.kernel = kernel;
        if phi < self.best.0 {
            self.best = (phi, self.theta.clone(), self.kernel.clone());
        }
    }

    fn gradient(&mut self, xi: &[f64]) -> Result<(f64, Vec<f64>), SolveError> {
        let mut g = vec![0.0; self.theta.len()];
        let mut gx = vec![0.0; xi.len()];
        let f = self
            .problem
            .gradients_into(&mut self.ws, &self.theta, xi, &mut g, &mut gx)?;
        Ok((f, g))
    }

    fn record(&mut self, clock: &Instant) -> Result<IterRecord, SolveError> {
        let xi = self.kernel.values().to_vec();
        let (_, g) = self.gradient(&xi)?;
        let gm = gradient_mapping_theta(self.policy.as_ref(), &self.theta, &g, 1.0);
        Ok(IterRecord {
            phase: 1,
            iteration: self.k,
            objective: self.phi,
            grad_map_theta: norm(&gm),
            grad_map_xi: 0.0,
            residual: None,
            samples: 0,
            seconds: clock.elapsed().as_secs_f64(),
        })
    }

    fn finish(self, status: Status, seconds: f64) -> GlobalResult {
        let (phi, theta, kernel) = self.best;
        GlobalResult {
            status,
            policy: self.problem.policy_of(&theta),
            theta,
            worst_case: phi,
            kernel,
            candidates: self.candidates,
            iterations: self.k,
            seconds,
            interior_steps: self.interior_steps,
            failure: self.failure,
            gap: self.gap,
        }
    }
}

/// Whether an error says the utility is undefined at a point (outside its domain).
pub(crate) fn is_domain(e: &SolveError) -> bool {
    use crate::eval::EvalError;
    use crate::utility::UtilityError;
    matches!(
        e,
        SolveError::Eval(EvalError::Utility(UtilityError::Domain { .. }))
            | SolveError::Utility(UtilityError::Domain { .. })
            | SolveError::Eval(EvalError::Utility(UtilityError::Infeasible { .. }))
            | SolveError::Utility(UtilityError::Infeasible { .. })
    )
}

/// Algorithm 2 as a [`Solver`].
pub struct Algorithm2<'a> {
    core: Core<'a>,
    s: Algorithm2Settings,
    sigma: f64,
    /// The entries of `θ` of offered actions, and each state's range among them.
    offered: Vec<usize>,
    rows: Vec<std::ops::Range<usize>>,
    /// The best lower bound on the min-max found so far.
    lower: f64,
    /// The worst case (its bits) of the best iterate last certified.
    certified: Option<u64>,
}

impl<'a> Algorithm2<'a> {
    /// On a direct policy; `utility` twice (shared and borrowed) for the evaluations.
    pub fn new(
        mdp: &'a Mdp,
        set: &'a dyn RectangularSet,
        utility: &'a Arc<dyn Utility>,
        policy: Arc<dyn PolicyParameterization>,
        settings: Algorithm2Settings,
    ) -> Result<Self, SolveError> {
        if policy.name() != "direct" {
            return Err(SolveError::Setting {
                field: "policy",
                value: policy.name().into(),
                reason: "Algorithm 2 needs the direct policy parameterization",
            });
        }
        check_tolerances(settings.tolerance, &settings.evaluation)?;
        if !(settings.gap.is_finite() && settings.gap >= 0.0) {
            return Err(SolveError::Setting {
                field: "gap",
                value: settings.gap.to_string(),
                reason: "must be a non-negative number (0: no gap check)",
            });
        }
        if settings.gap_every == 0 {
            return Err(SolveError::Setting {
                field: "gap_every",
                value: "0".into(),
                reason: "must be at least 1",
            });
        }
        for (field, v) in [
            ("beta", settings.beta),
            ("sigma", settings.sigma),
            ("epsilon", settings.epsilon),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(SolveError::Setting {
                    field,
                    value: v.to_string(),
                    reason: "must be positive",
                });
            }
        }
        let na = mdp.n_actions();
        let mask = policy.mask().clone();
        let mut offered = Vec::with_capacity(na * mdp.n_states());
        let mut rows = Vec::with_capacity(mdp.n_states());
        for s in 0..mdp.n_states() {
            let start = offered.len();
            offered.extend((s * na..(s + 1) * na).filter(|&i| mask.allows(i)));
            rows.push(start..offered.len());
        }
        let core = Core::new(
            mdp,
            set,
            utility.clone(),
            utility.as_ref(),
            policy,
            settings.evaluation.clone(),
        );
        Ok(Algorithm2 {
            core,
            s: settings,
            sigma: 1.0,
            offered,
            rows,
            lower: f64::NEG_INFINITY,
            certified: None,
        })
    }

    /// Every `gap_every` iterations, certifies the best iterate as `rrl certify` does: lower
    /// bounds at the nominal kernel, the iterate's worst kernel and, for a linear utility, the
    /// saddle kernel at its robust values, keeping the best bound; the certified gap is the
    /// best worst case found less it. The worst kernel is the one this run's robust evaluation
    /// found (with the default settings the one `rrl certify` finds); the nominal kernel is
    /// bounded once, and a best iterate already certified is not certified again (its bounds
    /// cannot change).
    fn check_gap(&mut self) {
        if self.s.gap <= 0.0 || !self.core.k.is_multiple_of(self.s.gap_every) {
            return;
        }
        let c = &self.core;
        let best = c.best.0.to_bits();
        if self.certified == Some(best) {
            return;
        }
        let pi = c.problem.policy_of(&c.best.1);
        let bound = |k: &Kernel| {
            crate::certify::lower_bound(c.mdp, k, c.utility, &c.eval.eval)
                .ok()
                .map(|b| b.value)
        };
        // Where no bound can be had (e.g. a conic solver's trouble) that kernel is skipped.
        let mut lower = Vec::new();
        if self.certified.is_none() {
            lower.push(bound(c.set.nominal()));
        }
        lower.push(bound(&c.best.2));
        if let Ok(Some(saddle)) =
            crate::certify::saddle_kernel(c.mdp, c.set, c.utility, &c.eval.eval, &pi, None)
        {
            lower.push(bound(&saddle));
        }
        self.certified = Some(best);
        for l in lower.into_iter().flatten().filter(|l| l.is_finite()) {
            self.lower = self.lower.max(l);
        }
        if self.lower.is_finite() {
            self.core.gap = Some(self.core.best.0 - self.lower);
        }
    }

    /// Starts from `θ` (projected onto `Θ`) instead of the uniform policy.
    pub fn with_start(mut self, mut theta: Vec<f64>) -> Self {
        self.core.policy.project(&mut theta);
        self.core.start_at(theta);
        self
    }

    /// `argmin` over `Θ ∩ ball(θ_k, β_k)` of `⟨G q, θ − θ_k⟩ + (σ_k/2)‖θ − θ_k‖²`, over the
    /// offered actions (the others stay 0) and above the policy's floor.
    fn step_for(&self, gq: &[f64], beta_k: f64, sigma_k: f64) -> Vec<f64> {
        let th = &self.core.theta;
        let center: Vec<f64> = self.offered.iter().map(|&i| th[i]).collect();
        let mut y: Vec<f64> = self
            .offered
            .iter()
            .map(|&i| th[i] - gq[i] / sigma_k)
            .collect();
        let floor = self.core.policy.floor();
        project_simplices_ball(&mut y, &center, &self.rows, beta_k, floor);
        let mut out = vec![0.0; th.len()];
        for (&i, v) in self.offered.iter().zip(&y) {
            out[i] = *v;
        }
        out
    }
}

impl Solver for Algorithm2<'_> {
    type Output = GlobalResult;

    fn init(&mut self, clock: &Instant) -> Result<IterRecord, SolveError> {
        let theta = self.core.theta.clone();
        let nominal = self.core.set.nominal().values().to_vec();
        self.core.candidates.push(nominal.clone());
        let (phi, kernel) = self.core.evaluate(&theta)?;
        self.core.accept(theta, phi, kernel);
        let (_, g) = self.core.gradient(&nominal)?;
        self.sigma = self.s.sigma * norm(&g).max(1e-300);
        self.core.moved = f64::INFINITY;
        self.core.record(clock)
    }

    fn next_iter(&mut self, clock: &Instant) -> Result<IterRecord, SolveError> {
        let k = self.core.k as f64;
        let (beta_k, sigma_k) = (self.s.beta / (k + 2.0), self.sigma / (k + 2.0));
        let cands = self.core.candidates.clone();
        let mut fs = Vec::with_capacity(cands.len());
        let mut gs = Vec::with_capacity(cands.len());
        for c in &cands {
            let (f, g) = self.core.gradient(c)?;
            fs.push(f);
            gs.push(g);
        }
        let scale = fs.iter().fold(1e-300f64, |a, f| a.max(f.abs()));
        let eps_k = self.s.epsilon * scale / (k + 2.0);
        let n = self.core.theta.len();
        let m = cands.len();
        // Start from the worst candidate; projected ascent on A_k(q) with Danskin gradients.
        let mut q = vec![0.0; m];
        let worst = (0..m).fold(0, |b, j| if fs[j] > fs[b] { j } else { b });
        q[worst] = 1.0;
        let gnorm2 = gs
            .iter()
            .map(|g| g.iter().map(|x| x * x).sum::<f64>())
            .fold(0.0, f64::max);
        let mut lr = sigma_k / gnorm2.max(1e-300);
        let mut scratch = Vec::new();
        // A_k(q) and its Danskin gradient, with the step θ(q).
        let eval_q = |q: &[f64]| -> (f64, Vec<f64>, Vec<f64>) {
            let gq: Vec<f64> = (0..n)
                .map(|i| (0..m).map(|j| q[j] * gs[j][i]).sum())
                .collect();
            let th = self.step_for(&gq, beta_k, sigma_k);
            let d: Vec<f64> = th
                .iter()
                .zip(&self.core.theta)
                .map(|(a, b)| a - b)
                .collect();
            let grad: Vec<f64> = (0..m)
                .map(|j| fs[j] + gs[j].iter().zip(&d).map(|(a, b)| a * b).sum::<f64>())
                .collect();
            let a: f64 = q.iter().zip(&grad).map(|(a, b)| a * b).sum::<f64>()
                + 0.5 * sigma_k * d.iter().map(|x| x * x).sum::<f64>();
            (a, grad, th)
        };
        let (mut a_cur, mut grad, mut theta) = eval_q(&q);
        for _ in 0..self.s.inner_iterations.max(1) {
            let at_q: f64 = q.iter().zip(&grad).map(|(a, b)| a * b).sum();
            let top = grad.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            // Frank-Wolfe gap of the concave A_k: max_q' A ≤ A(q) + gap.
            if top - at_q <= eps_k || m == 1 {
                break;
            }
            let mut trial: Vec<f64> = q.iter().zip(&grad).map(|(a, g)| a + lr * g).collect();
            simplex::project_floor(&mut trial, 0.0, 1.0, &mut scratch);
            let (a_new, g_new, th_new) = eval_q(&trial);
            if a_new >= a_cur {
                (q, a_cur, grad, theta) = (trial, a_new, g_new, th_new);
                lr *= 1.5;
            } else {
                lr *= 0.5;
            }
        }
        self.core.k += 1;
        // Keep the candidates the mixture uses and the most recent ones (bounded work).
        let keep: Vec<bool> = (0..m).map(|j| q[j] > 0.0 || j + KEEP_RECENT >= m).collect();
        let mut j = 0;
        self.core.candidates.retain(|_| {
            j += 1;
            keep[j - 1]
        });
        let (theta, phi, kernel) = self.core.evaluate_step(theta)?;
        self.core.accept(theta, phi, kernel);
        self.check_gap();
        self.core.record(clock)
    }

    fn terminate(&self) -> Option<Status> {
        if self.core.moved <= self.s.tolerance || self.core.gap.is_some_and(|g| g <= self.s.gap) {
            Some(Status::Converged)
        } else if self.core.k >= self.s.k {
            // The method's schedule has run its course (its guarantee is O(1/K) + max ε_k).
            Some(Status::Finished)
        } else {
            None
        }
    }

    fn planned_records(&self) -> usize {
        self.s.k + 1
    }

    fn finish(self, status: Status, seconds: f64) -> GlobalResult {
        self.core.finish(status, seconds)
    }

    fn fail(&mut self, error: &SolveError) {
        self.core.failure = Some(error.to_string());
    }
}

/// The double-loop robust policy gradient as a [`Solver`].
pub struct DoubleLoop<'a> {
    core: Core<'a>,
    s: DoubleLoopSettings,
    /// `‖G_θ‖` of the first record, and of the last.
    g0: f64,
    g_last: f64,
    eta: f64,
    eta0: f64,
    stalled: bool,
    flat: usize,
    window: f64,
}

impl<'a> DoubleLoop<'a> {
    /// The double loop on a direct policy; `utility` twice (shared and borrowed) for the evaluations.
    pub fn new(
        mdp: &'a Mdp,
        set: &'a dyn RectangularSet,
        utility: &'a Arc<dyn Utility>,
        policy: Arc<dyn PolicyParameterization>,
        settings: DoubleLoopSettings,
    ) -> Result<Self, SolveError> {
        check_tolerances(settings.tolerance, &settings.evaluation)?;
        if !(settings.step.is_finite() && settings.step > 0.0) {
            return Err(SolveError::Setting {
                field: "step",
                value: settings.step.to_string(),
                reason: "must be positive",
            });
        }
        if !(settings.stationarity.is_finite() && settings.stationarity >= 0.0) {
            return Err(SolveError::Setting {
                field: "stationarity",
                value: settings.stationarity.to_string(),
                reason: "must be non-negative",
            });
        }
        let core = Core::new(
            mdp,
            set,
            utility.clone(),
            utility.as_ref(),
            policy,
            settings.evaluation.clone(),
        );
        Ok(DoubleLoop {
            core,
            s: settings,
            g0: f64::INFINITY,
            g_last: f64::INFINITY,
            eta: 0.0,
            eta0: 0.0,
            stalled: false,
            flat: 0,
            window: f64::INFINITY,
        })
    }

    /// Starts from `θ` (projected onto `Θ`) instead of the uniform policy.
    pub fn with_start(mut self, mut theta: Vec<f64>) -> Self {
        self.core.policy.project(&mut theta);
        self.core.start_at(theta);
        self
    }
}

impl Solver for DoubleLoop<'_> {
    type Output = GlobalResult;

    fn init(&mut self, clock: &Instant) -> Result<IterRecord, SolveError> {
        let theta = self.core.theta.clone();
        let (phi, kernel) = self.core.evaluate(&theta)?;
        self.core.accept(theta, phi, kernel);
        let xi = self.core.kernel.values().to_vec();
        let (_, g) = self.core.gradient(&xi)?;
        let gmax = g.iter().fold(0.0f64, |a, x| a.max(x.abs()));
        self.eta = self.s.step / gmax.max(1e-300);
        self.eta0 = self.eta;
        self.core.moved = f64::INFINITY;
        let rec = self.core.record(clock)?;
        self.g0 = rec.grad_map_theta;
        self.g_last = rec.grad_map_theta;
        Ok(rec)
    }

    fn next_iter(&mut self, clock: &Instant) -> Result<IterRecord, SolveError> {
        let xi = self.core.kernel.values().to_vec();
        let (_, g) = self.core.gradient(&xi)?;
        self.core.k += 1;
        // Stationary at the worst kernel: the projected step of the starting size is null.
        let mut probe: Vec<f64> = self
            .core
            .theta
            .iter()
            .zip(&g)
            .map(|(t, gi)| t - self.eta0 * gi)
            .collect();
        self.core.policy.project(&mut probe);
        let gm = probe
            .iter()
            .zip(&self.core.theta)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        if gm <= self.s.tolerance {
            self.core.moved = 0.0;
            return self.core.record(clock);
        }
        // Backtracking on the worst case from a long step (2¹⁰ times the last accepted one,
        // which may reach a vertex): halve until Φ decreases.
        self.eta *= 1024.0;
        for _ in 0..80 {
            let mut theta: Vec<f64> = self
                .core
                .theta
                .iter()
                .zip(&g)
                .map(|(t, gi)| t - self.eta * gi)
                .collect();
            self.core.policy.project(&mut theta);
            let (phi, kernel) = match self.core.evaluate(&theta) {
                Ok(r) => r,
                // Outside the utility's domain (a policy entry at 0 under a logarithm): a
                // shorter step stays inside, as the current iterate is.
                Err(e) if is_domain(&e) => {
                    self.core.interior_steps += 1;
                    self.eta *= 0.5;
                    continue;
                }
                Err(e) => return Err(e),
            };
            if phi <= self.core.phi + 1e-14 * self.core.phi.abs() {
                // Progress is judged on Φ: less than a 1e-12 relative decrease over
                // STALL_AFTER steps is a stall.
                if !self.window.is_finite() || phi < self.window - 1e-12 * self.window.abs() {
                    self.flat = 0;
                    self.window = phi;
                } else {
                    self.flat += 1;
                    self.stalled = self.flat >= STALL_AFTER;
                }
                self.core.accept(theta, phi, kernel);
                self.core.moved = f64::INFINITY; // convergence is judged by the gradient mapping
                let rec = self.core.record(clock)?;
                self.g_last = rec.grad_map_theta;
                return Ok(rec);
            }
            self.eta *= 0.5;
        }
        // No step decreases the worst case: a kink or a stationary point of Φ.
        self.stalled = true;
        self.core.record(clock)
    }

    fn terminate(&self) -> Option<Status> {
        if self.core.moved <= self.s.tolerance || self.g_last <= self.s.stationarity * self.g0 {
            Some(Status::Converged)
        } else if self.stalled {
            Some(Status::Stalled)
        } else if self.core.k >= self.s.k {
            Some(Status::MaxIterations)
        } else {
            None
        }
    }

    fn planned_records(&self) -> usize {
        self.s.k + 1
    }

    fn finish(self, status: Status, seconds: f64) -> GlobalResult {
        self.core.finish(status, seconds)
    }

    fn fail(&mut self, error: &SolveError) {
        self.core.failure = Some(error.to_string());
    }
}

/// The stopping tolerance and the robust evaluation's must be non-negative numbers.
fn check_tolerances(tolerance: f64, evaluation: &RobustEvalSettings) -> Result<(), SolveError> {
    for (field, v) in [
        ("tolerance", tolerance),
        ("evaluation.tolerance", evaluation.tolerance),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            return Err(SolveError::Setting {
                field,
                value: v.to_string(),
                reason: "must be a non-negative number",
            });
        }
    }
    Ok(())
}
