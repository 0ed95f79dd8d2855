//! Utilities `f(λ)` of the occupancy measure (SPEC §4) behind one trait.
//!
//! A utility gives its value, its pseudo-cost `r = ∇_λ f(λ)`, a domain check that returns a
//! clear error (never a NaN) and whether it is convex. Implement [`Utility`] for a utility of
//! your own and every solver accepts it.

mod constrained;
mod distance;
mod entropy;
mod entropy_regularized;
mod kl;
mod linear;
mod sum;
mod transition;

pub use constrained::{Constrained, ConstraintForm};
pub use distance::Distance;
pub use entropy::{StateActionEntropy, StateEntropy};
pub use entropy_regularized::EntropyRegularized;
pub use kl::KlImitation;
pub use linear::Linear;
pub use sum::Sum;
pub use transition::OnTransitions;

use crate::model::TransitionCost;

/// A utility written for a conic solver: LP, exponential cones, second-order cone / quadratic.
#[derive(Clone, Debug, PartialEq)]
pub enum ConicForm {
    /// `⟨c, λ⟩`.
    Linear(Vec<f64>),
    /// `Σ_s λ(s) log λ(s)`.
    StateEntropy,
    /// `Σ λ(s,a) log λ(s,a)`.
    StateActionEntropy,
    /// `Σ λ log(λ/λ_E)`.
    KlImitation(Vec<f64>),
    /// `½‖λ − λ_E‖²`.
    Distance(Vec<f64>),
    /// `Σ λ(s,a)[c(s,a) + μ log(λ(s,a)/λ(s))]`.
    EntropyRegularized {
        /// The cost `c[s·A + a]`.
        cost: Vec<f64>,
        /// The weight μ.
        mu: f64,
    },
    /// `⟨c₀, λ⟩` with a barrier or penalty on `⟨c_i, λ⟩ ≤ τ_i`.
    Constrained {
        /// The objective cost `c₀[s·A + a]`.
        objective: Vec<f64>,
        /// The constraints `(c_i, τ_i)`.
        constraints: Vec<(Vec<f64>, f64)>,
        /// The weight μ.
        mu: f64,
        /// Barrier or penalty.
        form: ConstraintForm,
    },
    /// `Σ_j w_j f_j`.
    Sum(Vec<(f64, ConicForm)>),
}

/// Sizes of the occupancy array `λ[s * n_actions + a]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shape {
    /// Number of states.
    pub n_states: usize,
    /// Number of actions.
    pub n_actions: usize,
}

impl Shape {
    /// `n_states × n_actions`.
    pub fn new(n_states: usize, n_actions: usize) -> Self {
        Shape {
            n_states,
            n_actions,
        }
    }
    /// `S·A`.
    pub fn len(&self) -> usize {
        self.n_states * self.n_actions
    }
    /// Whether `S·A = 0`.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Why a utility cannot be evaluated at an occupancy.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum UtilityError {
    #[error("utility {utility}: λ(s={state}{}) = {value:e}: {reason}", action.map(|a| format!(", a={a}")).unwrap_or_default())]
    /// The utility is undefined at an occupancy entry (a logarithm of 0, ...).
    Domain {
        /// The utility's name.
        utility: &'static str,
        /// The state.
        state: usize,
        /// The action.
        action: Option<usize>,
        /// The value given.
        value: f64,
        /// Why.
        reason: &'static str,
    },
    #[error("utility {utility}: constraint {index} is violated or active (slack τ − ⟨c, λ⟩ = {slack:e}); the log barrier needs a strictly feasible point")]
    /// Utility `utility`: constraint `index` is violated or active (slack τ − ⟨c, λ⟩ = `slack`); the log barrier needs a strictly feasible point.
    Infeasible {
        /// The utility's name.
        utility: &'static str,
        /// Which constraint (0-based).
        index: usize,
        /// Its slack (≤ 0).
        slack: f64,
    },
    #[error("utility {utility}: {what} has {got} entries, the model needs {expected}")]
    /// Utility `utility`: `what` has `got` entries, the model needs `expected`.
    Dimension {
        /// The utility's name.
        utility: &'static str,
        /// What was wrong in size.
        what: &'static str,
        /// How many were expected.
        expected: usize,
        /// How many were given.
        got: usize,
    },
    #[error("utility {utility}: {message}")]
    /// Utility `utility`: `message`.
    Invalid {
        /// The utility's name.
        utility: &'static str,
        /// What is wrong.
        message: String,
    },
}

/// A utility of the occupancy measure (SPEC §4). The agent minimizes it.
pub trait Utility: Send + Sync {
    /// The SPEC name (`linear`, `state-entropy`, ...).
    fn name(&self) -> &'static str;
    /// `f(λ)`.
    fn value(&self, shape: Shape, lambda: &[f64]) -> Result<f64, UtilityError>;
    /// `r = ∇_λ f(λ)`, written into `out` (same layout as `λ`).
    fn pseudo_cost(
        &self,
        shape: Shape,
        lambda: &[f64],
        out: &mut [f64],
    ) -> Result<(), UtilityError>;
    /// Whether `f` is convex in `λ`.
    fn is_convex(&self) -> bool;
    /// The cost vector when `f` is linear, `f(λ) = ⟨c, λ⟩` (enables exact robust DP).
    fn linear_cost(&self) -> Option<&[f64]> {
        None
    }
    /// Whether `f` or its pseudo-cost is undefined where a policy entry `π(a|s)` is 0 at a
    /// reachable state (a logarithm of `λ(s,a)`): solvers then keep policy iterates strictly
    /// inside the simplex.
    fn needs_interior_policy(&self) -> bool {
        false
    }
    /// Costs on the model's transitions that this utility adds as `⟨c_ξ, λ⟩`, where
    /// `c_ξ(s,a) = Σ_{s'} ξ(s,a,s') c(s,a,s')` moves with the kernel (SPEC §1); `None` for a
    /// utility of `λ` alone. [`Self::value`], [`Self::pseudo_cost`], [`Self::linear_cost`] and
    /// [`Self::conic_form`] leave this term out: evaluators that know the kernel add it.
    fn transition_cost(&self) -> Option<&TransitionCost> {
        None
    }
    /// The utility as a conic program (for the lower bounds of SPEC §9); `None` for a utility
    /// without one, which then gets a first-order method.
    fn conic_form(&self) -> Option<ConicForm> {
        None
    }
    /// Checks that `λ` lies where value and pseudo-cost are finite.
    fn check_domain(&self, shape: Shape, lambda: &[f64]) -> Result<(), UtilityError> {
        let mut r = vec![0.0; lambda.len()];
        self.value(shape, lambda)?;
        self.pseudo_cost(shape, lambda, &mut r)
    }
}

pub(crate) fn check_len(
    utility: &'static str,
    what: &'static str,
    expected: usize,
    got: usize,
) -> Result<(), UtilityError> {
    if expected == got {
        Ok(())
    } else {
        Err(UtilityError::Dimension {
            utility,
            what,
            expected,
            got,
        })
    }
}

/// Errors for negative or non-finite entries of λ.
pub(crate) fn check_nonnegative(
    utility: &'static str,
    shape: Shape,
    lambda: &[f64],
) -> Result<(), UtilityError> {
    check_len(utility, "the occupancy", shape.len(), lambda.len())?;
    for (i, &v) in lambda.iter().enumerate() {
        if !(v.is_finite() && v >= 0.0) {
            return Err(UtilityError::Domain {
                utility,
                state: i / shape.n_actions,
                action: Some(i % shape.n_actions),
                value: v,
                reason: "an occupancy must be finite and non-negative",
            });
        }
    }
    Ok(())
}

/// State occupancy `λ(s) = Σ_a λ(s,a)`.
pub fn state_occupancy(shape: Shape, lambda: &[f64]) -> Vec<f64> {
    lambda
        .chunks(shape.n_actions)
        .map(|c| c.iter().sum())
        .collect()
}
