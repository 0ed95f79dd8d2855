//! Exact robust dynamic programming for the linear utility (SPEC §9): robust value iteration
//! (Jacobi and Gauss-Seidel), robust modified policy iteration and partial policy iteration
//! (Ho, Petrik and Wiesemann), all driven by [`super::run`].
//!
//! Stopping rule: for a γ-contraction `G` (the optimal operator `T`, or one Gauss-Seidel sweep),
//! `‖G v − v*‖∞ ≤ γ/(1−γ) ‖G v − v‖∞`. Every method stops once that bound is at most the
//! requested tolerance and returns `G v`, so the reported values are within `tolerance` of the
//! robust optimum, and the bound itself is reported.

use std::time::Instant;

use super::{IterRecord, SolveError, Solver, Status};
use crate::eval::linear::LinearSettings;
use crate::model::Kernel;
use crate::robust::{sup_dist, BellmanWorkspace, LinearEval, Nature, RobustMdp};

/// Which dynamic-programming method.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DpMethod {
    /// Robust value iteration, Jacobi (`v ← T v`).
    ValueIteration,
    /// Robust value iteration, Gauss-Seidel (states updated in place, in index order).
    GaussSeidel,
    /// Robust modified policy iteration: a greedy step, then applications of the robust
    /// policy operator (adaptive: until its residual is a fraction of the outer one).
    ModifiedPolicyIteration,
    /// Partial policy iteration: a greedy step, then robust evaluation of the greedy policy
    /// (policy iteration for nature with exact linear solves) to a shrinking tolerance.
    #[default]
    PartialPolicyIteration,
}

impl DpMethod {
    /// The name used in files and messages.
    pub fn name(self) -> &'static str {
        match self {
            DpMethod::ValueIteration => "robust-vi",
            DpMethod::GaussSeidel => "robust-vi-gs",
            DpMethod::ModifiedPolicyIteration => "robust-mpi",
            DpMethod::PartialPolicyIteration => "ppi",
        }
    }
}

impl std::fmt::Display for DpMethod {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// How robust MPI evaluates each greedy policy (see [`DpSettings::mpi_inner`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MpiInner {
    /// Adaptive, with nature's kernel from the greedy step held fixed in the inner sweeps
    /// (plain linear sweeps, as CRAAM's `mpi_jac`): far cheaper sweeps. Such a scheme can
    /// cycle on robust models, so once an outer residual fails to fall the inner sweeps
    /// switch to the robust policy operator for the rest of the solve.
    #[default]
    FixedNature,
    /// Inner sweeps of the robust policy operator until their change falls to
    /// `mpi_inner_fraction` of the outer residual.
    Adaptive,
    /// `mpi_steps − 1` sweeps of the robust policy operator (the textbook scheme).
    Fixed,
}

/// Settings of the robust DP solvers.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DpSettings {
    /// Which method (set from the algorithm's name when run from a problem).
    pub method: DpMethod,
    /// Guaranteed accuracy of the returned values, `‖v − v*‖∞ ≤ tolerance` (default 1e-6).
    pub tolerance: f64,
    /// Outer iterations at most (default 100,000).
    pub max_iterations: usize,
    /// Operator applications per MPI iteration with `mpi_inner = fixed` (default 20).
    pub mpi_steps: usize,
    /// How MPI evaluates each greedy policy (see [`MpiInner`]): sweeps until their change
    /// falls to `mpi_inner_fraction` times the outer residual (an inner tolerance tied to the
    /// outer one, as in CRAAM's MPI), at most `mpi_max_sweeps`; `fixed` applies the robust
    /// policy operator `mpi_steps − 1` times.
    pub mpi_inner: MpiInner,
    /// Adaptive MPI: the inner residual target as a fraction of the outer one (default 0.1).
    pub mpi_inner_fraction: f64,
    /// Adaptive MPI: policy-operator sweeps per iteration at most (default 1,000).
    pub mpi_max_sweeps: usize,
    /// PPI: the inner evaluation stops at a residual of this fraction of the outer one
    /// (times `1 − γ`), default 0.1.
    pub ppi_inner_fraction: f64,
    /// PPI: linear solves per inner evaluation at most (default 1,000).
    pub ppi_max_solves: usize,
    /// Whether nature is adversarial or cooperative.
    pub nature: Nature,
    /// Linear-solve settings.
    pub linear: LinearSettings,
}

impl Default for DpSettings {
    fn default() -> Self {
        DpSettings {
            method: DpMethod::default(),
            tolerance: 1e-6,
            max_iterations: 100_000,
            mpi_steps: 20,
            mpi_inner: MpiInner::FixedNature,
            mpi_inner_fraction: 0.1,
            mpi_max_sweeps: 1000,
            ppi_inner_fraction: 0.1,
            ppi_max_solves: 1000,
            nature: Nature::Adversarial,
            linear: LinearSettings::default(),
        }
    }
}

/// What a robust DP solve returns. Values and objective are in the model's sense.
#[derive(Clone, Debug)]
pub struct DpResult {
    /// How the solve ended.
    pub status: Status,
    /// The method that ran.
    pub method: DpMethod,
    /// Robust values `v(s)`, within `error_bound` of the optimum, in the model's sense.
    pub values: Vec<f64>,
    /// `ρᵀ v`, in the model's sense.
    pub objective: f64,
    /// The robust policy `π[s][a]` (greedy for the last iterate; randomized for s-rect sets).
    pub policy: Vec<f64>,
    /// Nature's response to `policy` at the last iterate (on the set's pattern).
    pub kernel: Kernel,
    /// Outer iterations.
    pub iterations: usize,
    /// The last residual `‖G v − v‖∞` and the guarantee `γ/(1−γ)·residual` it gives.
    pub residual: f64,
    /// The guarantee `‖v − v*‖∞ ≤ error_bound`.
    pub error_bound: f64,
    /// Operator applications (state sweeps) and linear solves used.
    pub sweeps: usize,
    /// Linear solves over the whole run.
    pub linear_solves: usize,
    /// Seconds it ran.
    pub seconds: f64,
    /// One line for people.
    pub message: String,
}

/// A robust DP solve as a [`Solver`] for the driver loop.
pub struct RobustDp<'a> {
    rmdp: RobustMdp<'a>,
    settings: DpSettings,
    v: Vec<f64>,
    /// `G v`: the current estimate.
    tv: Vec<f64>,
    pi: Vec<f64>,
    xi: Vec<f64>,
    ws: BellmanWorkspace,
    lin: LinearEval,
    residual: f64,
    iterations: usize,
    sweeps: usize,
    solves: usize,
    failure: Option<String>,
    /// The smallest residual so far and the iterations since it last fell.
    best_residual: f64,
    since_best: usize,
    /// MPI with `fixed-nature` inner sweeps: set once an outer residual grew, after which the
    /// inner sweeps use the robust policy operator (whose scheme contracts).
    robust_inner: bool,
}

/// Iterations without a new smallest residual after which the residual is taken to have
/// reached the rounding floor (every method contracts it in exact arithmetic).
const STALL_AFTER: usize = 100;

impl<'a> RobustDp<'a> {
    /// A solve starting from `v = 0`. The nature setting of `settings` overrides the one of
    /// `rmdp`.
    pub fn new(mut rmdp: RobustMdp<'a>, settings: DpSettings) -> Result<Self, SolveError> {
        let bad = |field, value: f64, reason| {
            Err(SolveError::Setting {
                field,
                value: value.to_string(),
                reason,
            })
        };
        if !(settings.tolerance.is_finite() && settings.tolerance > 0.0) {
            return bad("tolerance", settings.tolerance, "must be a positive number");
        }
        if !(settings.mpi_inner_fraction > 0.0 && settings.mpi_inner_fraction <= 1.0) {
            return bad(
                "mpi_inner_fraction",
                settings.mpi_inner_fraction,
                "must lie in (0, 1]",
            );
        }
        if settings.mpi_max_sweeps == 0 {
            return bad("mpi_max_sweeps", 0.0, "must be at least 1");
        }
        if settings.mpi_steps == 0 {
            return bad("mpi_steps", 0.0, "must be at least 1");
        }
        if !(settings.ppi_inner_fraction > 0.0 && settings.ppi_inner_fraction < 1.0) {
            return bad(
                "ppi_inner_fraction",
                settings.ppi_inner_fraction,
                "must lie in (0, 1)",
            );
        }
        rmdp.nature = settings.nature;
        let (ns, na) = (rmdp.n_states(), rmdp.n_actions());
        let xi = rmdp.kernel_buffer();
        let lin = LinearEval::new(settings.linear.clone());
        Ok(RobustDp {
            rmdp,
            settings,
            v: vec![0.0; ns],
            tv: vec![0.0; ns],
            pi: vec![0.0; ns * na],
            xi,
            ws: BellmanWorkspace::default(),
            lin,
            residual: f64::INFINITY,
            iterations: 0,
            sweeps: 0,
            solves: 0,
            failure: None,
            best_residual: f64::INFINITY,
            since_best: 0,
            robust_inner: false,
        })
    }

    /// Starts from the given values instead of 0.
    pub fn with_initial_values(mut self, v: Vec<f64>) -> Self {
        assert_eq!(v.len(), self.v.len(), "one initial value per state");
        self.v = v;
        self
    }

    fn bound(&self) -> f64 {
        let g = self.rmdp.gamma();
        g / (1.0 - g) * self.residual
    }

    /// `tv = T v` with the greedy policy and nature's response, and the residual.
    fn greedy(&mut self) {
        self.rmdp.bellman_optimal(
            &self.v,
            &mut self.tv,
            &mut self.pi,
            &mut self.xi,
            &mut self.ws,
        );
        self.sweeps += 1;
        self.residual = sup_dist(&self.tv, &self.v);
    }

    fn record(&self, clock: &Instant) -> IterRecord {
        let rho = self.rmdp.mdp.initial();
        IterRecord {
            phase: 1,
            iteration: self.iterations,
            objective: rho.iter().zip(&self.tv).map(|(a, b)| a * b).sum(),
            grad_map_theta: 0.0,
            grad_map_xi: 0.0,
            residual: Some(self.residual),
            samples: 0,
            seconds: clock.elapsed().as_secs_f64(),
        }
    }
}

impl Solver for RobustDp<'_> {
    type Output = DpResult;

    fn init(&mut self, clock: &Instant) -> Result<IterRecord, SolveError> {
        match self.settings.method {
            DpMethod::GaussSeidel => {
                self.tv.copy_from_slice(&self.v);
                self.residual = self.rmdp.gauss_seidel_optimal(
                    &mut self.tv,
                    &mut self.pi,
                    &mut self.xi,
                    &mut self.ws,
                );
                self.sweeps += 1;
            }
            _ => self.greedy(),
        }
        Ok(self.record(clock))
    }

    fn next_iter(&mut self, clock: &Instant) -> Result<IterRecord, SolveError> {
        self.iterations += 1;
        match self.settings.method {
            DpMethod::ValueIteration => {
                std::mem::swap(&mut self.v, &mut self.tv);
                self.greedy();
            }
            DpMethod::GaussSeidel => {
                self.v.copy_from_slice(&self.tv);
                self.residual = self.rmdp.gauss_seidel_optimal(
                    &mut self.tv,
                    &mut self.pi,
                    &mut self.xi,
                    &mut self.ws,
                );
                self.sweeps += 1;
            }
            DpMethod::ModifiedPolicyIteration => {
                // v ← T_π^{m−1} (T v) with π greedy for v (m fixed, or until T_π's residual
                // is a fraction of the outer one).
                let target =
                    (self.settings.mpi_inner_fraction * self.residual).max(f64::MIN_POSITIVE);
                std::mem::swap(&mut self.v, &mut self.tv);
                let inner = match self.settings.mpi_inner {
                    MpiInner::FixedNature if self.robust_inner => MpiInner::Adaptive,
                    other => other,
                };
                let before = self.residual;
                let sweeps = match inner {
                    MpiInner::Fixed => self.settings.mpi_steps - 1,
                    _ => self.settings.mpi_max_sweeps,
                };
                for _ in 0..sweeps {
                    if inner == MpiInner::FixedNature {
                        self.rmdp
                            .sweep_fixed(&self.pi, &self.xi, &self.v, &mut self.tv);
                    } else {
                        self.rmdp.bellman_policy(
                            &self.pi,
                            &self.v,
                            &mut self.tv,
                            &mut self.xi,
                            &mut self.ws,
                        );
                    }
                    self.sweeps += 1;
                    let change = sup_dist(&self.v, &self.tv);
                    std::mem::swap(&mut self.v, &mut self.tv);
                    if inner != MpiInner::Fixed && (change <= target || change.is_nan()) {
                        break;
                    }
                }
                self.greedy();
                if inner == MpiInner::FixedNature
                    && (self.residual >= before || self.residual.is_nan())
                {
                    self.robust_inner = true;
                }
            }
            DpMethod::PartialPolicyIteration => {
                let g = self.rmdp.gamma();
                let target = (self.settings.ppi_inner_fraction * (1.0 - g) * self.residual)
                    .max(f64::MIN_POSITIVE);
                std::mem::swap(&mut self.v, &mut self.tv);
                let (solves, _, _) = self.rmdp.evaluate_policy(
                    &self.pi,
                    &mut self.v,
                    &mut self.xi,
                    target,
                    self.settings.ppi_max_solves,
                    &mut self.ws,
                    &mut self.lin,
                )?;
                self.solves += solves;
                self.sweeps += solves + 1;
                self.greedy();
            }
        }
        if self.residual < self.best_residual * (1.0 - 1e-12) {
            self.best_residual = self.residual;
            self.since_best = 0;
        } else {
            self.since_best += 1;
        }
        Ok(self.record(clock))
    }

    fn terminate(&self) -> Option<Status> {
        if self.bound() <= self.settings.tolerance {
            Some(Status::Converged)
        } else if self.since_best >= STALL_AFTER {
            // Double precision cannot reach the tolerance: the residual stopped falling.
            Some(Status::Stalled)
        } else if self.iterations >= self.settings.max_iterations {
            Some(Status::MaxIterations)
        } else {
            None
        }
    }

    fn planned_records(&self) -> usize {
        self.settings.max_iterations + 1
    }

    fn fail(&mut self, error: &SolveError) {
        self.failure = Some(error.to_string());
    }

    fn finish(self, status: Status, seconds: f64) -> DpResult {
        let mdp = self.rmdp.mdp;
        let bound = self.bound();
        let values: Vec<f64> = self.tv.iter().map(|&x| mdp.to_model_sense(x)).collect();
        let objective = mdp.initial().iter().zip(&values).map(|(a, b)| a * b).sum();
        let message = match status {
            Status::Failed => format!(
                "{} failed after {} iterations: {}",
                self.settings.method.name(),
                self.iterations,
                self.failure.as_deref().unwrap_or("unknown error")
            ),
            Status::Converged => format!(
                "{} converged: residual {:.3e}, values within {:.3e} of the robust optimum after {} iterations",
                self.settings.method.name(),
                self.residual,
                bound,
                self.iterations
            ),
            other => format!(
                "{} did not converge ({other:?}): residual {:.3e} guarantees only {:.3e} (tolerance {:.1e}) after {} iterations",
                self.settings.method.name(),
                self.residual,
                bound,
                self.settings.tolerance,
                self.iterations
            ),
        };
        DpResult {
            status,
            method: self.settings.method,
            values,
            objective,
            policy: self.pi,
            kernel: self.rmdp.kernel_of(self.xi),
            iterations: self.iterations,
            residual: self.residual,
            error_bound: bound,
            sweeps: self.sweeps,
            linear_solves: self.solves,
            seconds,
            message,
        }
    }
}

/// Solves a robust MDP with the driver loop and no observers.
pub fn solve(rmdp: RobustMdp<'_>, settings: DpSettings) -> Result<DpResult, SolveError> {
    super::run(
        RobustDp::new(rmdp, settings)?,
        &mut [],
        super::Limits::default(),
    )
}
