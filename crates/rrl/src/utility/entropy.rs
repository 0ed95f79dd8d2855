use super::{check_nonnegative, state_occupancy, ConicForm, Shape, Utility, UtilityError};
use crate::model::ActionMask;

/// Pure exploration: `f(λ) = Σ_s λ(s) log λ(s)` (negative state entropy, minimized).
#[derive(Clone, Copy, Debug, Default)]
pub struct StateEntropy;

/// `f(λ) = Σ_{s,a} λ(s,a) log λ(s,a)`.
#[derive(Clone, Debug, Default)]
pub struct StateActionEntropy {
    mask: ActionMask,
}

impl StateActionEntropy {
    /// The state-entropy utility.
    pub fn new() -> Self {
        StateActionEntropy::default()
    }
    /// Over the offered actions only (the others have `λ = 0` and pseudo-cost 0).
    pub fn masked(mask: ActionMask) -> Self {
        StateActionEntropy { mask }
    }
}

fn xlogx(x: f64) -> f64 {
    if x > 0.0 {
        x * x.ln()
    } else {
        0.0
    }
}

const ZERO_MASS: &str = "the pseudo-cost 1 + log λ is -∞ where λ = 0";

impl Utility for StateEntropy {
    fn name(&self) -> &'static str {
        "state-entropy"
    }
    fn value(&self, shape: Shape, lambda: &[f64]) -> Result<f64, UtilityError> {
        check_nonnegative(self.name(), shape, lambda)?;
        Ok(state_occupancy(shape, lambda).into_iter().map(xlogx).sum())
    }
    fn pseudo_cost(
        &self,
        shape: Shape,
        lambda: &[f64],
        out: &mut [f64],
    ) -> Result<(), UtilityError> {
        check_nonnegative(self.name(), shape, lambda)?;
        for (s, ls) in state_occupancy(shape, lambda).into_iter().enumerate() {
            if ls <= 0.0 {
                return Err(UtilityError::Domain {
                    utility: self.name(),
                    state: s,
                    action: None,
                    value: ls,
                    reason: ZERO_MASS,
                });
            }
            out[s * shape.n_actions..(s + 1) * shape.n_actions].fill(1.0 + ls.ln());
        }
        Ok(())
    }
    fn is_convex(&self) -> bool {
        true
    }
    fn conic_form(&self) -> Option<ConicForm> {
        Some(ConicForm::StateEntropy)
    }
}

impl Utility for StateActionEntropy {
    fn needs_interior_policy(&self) -> bool {
        true
    }
    fn name(&self) -> &'static str {
        "state-action-entropy"
    }
    fn value(&self, shape: Shape, lambda: &[f64]) -> Result<f64, UtilityError> {
        check_nonnegative(self.name(), shape, lambda)?;
        Ok(lambda.iter().copied().map(xlogx).sum())
    }
    fn pseudo_cost(
        &self,
        shape: Shape,
        lambda: &[f64],
        out: &mut [f64],
    ) -> Result<(), UtilityError> {
        check_nonnegative(self.name(), shape, lambda)?;
        for (i, (&l, o)) in lambda.iter().zip(out.iter_mut()).enumerate() {
            if !self.mask.allows(i) {
                *o = 0.0;
                continue;
            }
            if l <= 0.0 {
                return Err(UtilityError::Domain {
                    utility: self.name(),
                    state: i / shape.n_actions,
                    action: Some(i % shape.n_actions),
                    value: l,
                    reason: ZERO_MASS,
                });
            }
            *o = 1.0 + l.ln();
        }
        Ok(())
    }
    fn is_convex(&self) -> bool {
        true
    }
    fn conic_form(&self) -> Option<ConicForm> {
        Some(ConicForm::StateActionEntropy)
    }
}
