use super::{ConicForm, Shape, Utility, UtilityError};
use crate::model::TransitionCost;

/// `f(λ) + ⟨c_ξ, λ⟩` with `c_ξ(s,a) = Σ_{s'} ξ(s,a,s') c(s,a,s')` (SPEC §1): a utility whose
/// cost sits on the model's transitions, so that it moves with nature's kernel.
///
/// `value` and `pseudo_cost` are those of `f` alone: the kernel-dependent term is added by
/// whoever knows the kernel (exact evaluation, robust Bellman operators, the sampler, the
/// certificates), through [`Utility::transition_cost`].
pub struct OnTransitions {
    inner: Box<dyn Utility>,
    cost: TransitionCost,
}

impl OnTransitions {
    /// `inner` plus the costs `cost` (internal sense) on the transitions.
    pub fn new(inner: Box<dyn Utility>, cost: TransitionCost) -> Self {
        OnTransitions { inner, cost }
    }
}

impl Utility for OnTransitions {
    fn name(&self) -> &'static str {
        self.inner.name()
    }
    fn value(&self, shape: Shape, lambda: &[f64]) -> Result<f64, UtilityError> {
        self.inner.value(shape, lambda)
    }
    fn pseudo_cost(
        &self,
        shape: Shape,
        lambda: &[f64],
        out: &mut [f64],
    ) -> Result<(), UtilityError> {
        self.inner.pseudo_cost(shape, lambda, out)
    }
    fn is_convex(&self) -> bool {
        self.inner.is_convex()
    }
    fn linear_cost(&self) -> Option<&[f64]> {
        self.inner.linear_cost()
    }
    fn conic_form(&self) -> Option<ConicForm> {
        self.inner.conic_form()
    }
    fn transition_cost(&self) -> Option<&TransitionCost> {
        Some(&self.cost)
    }
    fn needs_interior_policy(&self) -> bool {
        self.inner.needs_interior_policy()
    }
    fn check_domain(&self, shape: Shape, lambda: &[f64]) -> Result<(), UtilityError> {
        self.inner.check_domain(shape, lambda)
    }
}
