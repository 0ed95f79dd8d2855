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
use crate::model::{Kernel, Mdp};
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
    pub occupancy: OccupancyMode,
    pub linear: LinearSettings,
}

/// Why an exact evaluation failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Linear(#[from] LinearError),
    #[error(transparent)]
    Utility(#[from] UtilityError),
    #[error("{what}: expected {expected} entries, got {got}")]
    Dimension {
        what: &'static str,
        expected: usize,
        got: usize,
    },
}

/// The result of one exact evaluation; vectors use the layout `[s * n_actions + a]`.
#[derive(Clone, Debug)]
pub struct Evaluation {
    pub shape: Shape,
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

    /// Entrywise direct kernel gradient `γ λ(s,a) V^r(s')` over `kernel`'s pattern.
    pub fn direct_kernel_gradient(&self, kernel: &Kernel, out: &mut [f64]) {
        let p = kernel.pattern();
        let na = self.shape.n_actions;
        for s in 0..self.shape.n_states {
            for a in 0..na {
                let w = self.gamma * self.occupancy[s * na + a];
                for k in p.row(s, a) {
                    out[k] = w * self.v[p.cols()[k] as usize];
                }
            }
        }
    }
}

/// Reusable workspace for exact evaluations: call it thousands of times without allocating.
pub struct Evaluator {
    settings: EvalSettings,
    weights: Vec<f64>,
    rhs: Vec<f64>,
    d: Vec<f64>,
    linear: LinearWorkspace,
    eval: Evaluation,
}

impl Evaluator {
    pub fn new(shape: Shape, settings: EvalSettings) -> Self {
        Evaluator {
            settings,
            weights: Vec::new(),
            rhs: vec![0.0; shape.n_states],
            d: vec![0.0; shape.n_states],
            linear: LinearWorkspace::default(),
            eval: Evaluation::new(shape),
        }
    }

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
        let shape = self.eval.shape;
        let p = kernel.pattern();
        let (ns, na) = (shape.n_states, shape.n_actions);
        let dims = [
            ("kernel states", ns, p.n_states()),
            ("kernel actions", na, p.n_actions()),
            ("initial distribution", ns, initial.len()),
            ("policy", shape.len(), pi.len()),
        ];
        for (what, expected, got) in dims {
            if expected != got {
                return Err(EvalError::Dimension { what, expected, got });
            }
        }
        self.weights.resize(p.nnz(), 0.0);
        let vals = kernel.values();
        for s in 0..ns {
            for a in 0..na {
                let w = pi[s * na + a];
                for k in p.row(s, a) {
                    self.weights[k] = w * vals[k];
                }
            }
        }
        let m = PolicyMatrix {
            pattern: p,
            weights: &self.weights,
            gamma,
        };
        let scale = self.settings.occupancy.scale(gamma);
        let e = &mut self.eval;
        e.gamma = gamma;
        self.linear.prepare(&m, &self.settings.linear)?;
        let (it_d, res_d) = self.linear.solve(&m, &self.settings.linear, true, initial, &mut self.d)?;
        for s in 0..ns {
            e.state_occupancy[s] = scale * self.d[s];
            for a in 0..na {
                e.occupancy[s * na + a] = e.state_occupancy[s] * pi[s * na + a];
            }
        }
        e.objective = utility.value(shape, &e.occupancy)?;
        utility.pseudo_cost(shape, &e.occupancy, &mut e.pseudo_cost)?;
        for s in 0..ns {
            self.rhs[s] = (0..na).map(|a| pi[s * na + a] * e.pseudo_cost[s * na + a]).sum();
        }
        let (it_v, res_v) = self.linear.solve(&m, &self.settings.linear, false, &self.rhs, &mut e.v)?;
        e.report = SolveReport {
            method: self.linear.method_name(),
            iterations: it_d + it_v,
            residual_occupancy: res_d,
            residual_value: res_v,
        };
        for s in 0..ns {
            for a in 0..na {
                let mut acc = 0.0;
                for k in p.row(s, a) {
                    acc += vals[k] * e.v[p.cols()[k] as usize];
                }
                e.q[s * na + a] = e.pseudo_cost[s * na + a] + gamma * acc;
            }
        }
        if !e.objective.is_finite() {
            return Err(EvalError::Utility(UtilityError::Invalid {
                utility: utility.name(),
                message: format!("f(λ) = {} is not finite", e.objective),
            }));
        }
        Ok(&self.eval)
    }
}

/// A differentiable problem `F(θ, ξ) = f(λ_{θ,ξ})`: model data, utility and parameterizations.
#[derive(Clone)]
pub struct Problem {
    pub gamma: f64,
    pub initial: Vec<f64>,
    pub utility: Arc<dyn Utility>,
    pub policy: Arc<dyn PolicyParameterization>,
    pub kernel: Arc<dyn KernelParameterization>,
    pub settings: EvalSettings,
}

/// Buffers for [`Problem`] evaluations.
pub struct ProblemWorkspace {
    pub evaluator: Evaluator,
    pi: Vec<f64>,
    kernel: Kernel,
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

    pub fn shape(&self) -> Shape {
        self.policy.shape()
    }

    pub fn workspace(&self) -> ProblemWorkspace {
        let pattern = self.kernel.pattern().clone();
        ProblemWorkspace {
            evaluator: Evaluator::new(self.shape(), self.settings.clone()),
            pi: vec![0.0; self.shape().len()],
            kernel: Kernel::new(pattern.clone(), vec![0.0; pattern.nnz()]),
            direct: vec![0.0; pattern.nnz()],
        }
    }

    /// Evaluates at `(θ, ξ)`.
    pub fn evaluate<'w>(&self, ws: &'w mut ProblemWorkspace, theta: &[f64], xi: &[f64]) -> Result<&'w Evaluation, EvalError> {
        self.policy.policy(theta, &mut ws.pi);
        self.kernel.kernel_values(xi, ws.kernel.values_mut());
        ws.evaluator
            .evaluate(self.gamma, &self.initial, &ws.kernel, &ws.pi, self.utility.as_ref())
    }

    /// `F(θ, ξ)`.
    pub fn objective(&self, ws: &mut ProblemWorkspace, theta: &[f64], xi: &[f64]) -> Result<f64, EvalError> {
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
        let e = ws.evaluator.last();
        self.policy.gradient(theta, &ws.pi, e.gradient_inputs(), g_theta);
        e.direct_kernel_gradient(&ws.kernel, &mut ws.direct);
        self.kernel.gradient(xi, &ws.direct, g_xi);
        Ok(e.objective)
    }

    /// The current policy `π_θ` (after [`Self::evaluate`]).
    pub fn policy_of(&self, theta: &[f64]) -> Vec<f64> {
        let mut pi = vec![0.0; self.shape().len()];
        self.policy.policy(theta, &mut pi);
        pi
    }
}

/// `G_θ = (θ − Proj_Θ(θ − b ∇_θ F)) / b` (SPEC §5).
pub fn gradient_mapping_theta(policy: &dyn PolicyParameterization, theta: &[f64], grad: &[f64], b: f64) -> Vec<f64> {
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
