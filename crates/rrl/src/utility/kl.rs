use super::{check_len, check_nonnegative, ConicForm, Shape, Utility, UtilityError};
use crate::model::ActionMask;

/// Imitation: `f(λ) = Σ λ log(λ / λ_E)` with `λ_E` an expert occupancy.
#[derive(Clone, Debug)]
pub struct KlImitation {
    expert: Vec<f64>,
    mask: ActionMask,
}

impl KlImitation {
    /// `expert[s * n_actions + a]`: the expert's occupancy, in the same convention as `λ`.
    pub fn new(expert: Vec<f64>) -> Self {
        KlImitation {
            expert,
            mask: ActionMask::default(),
        }
    }
    /// Over the offered actions only (the others have `λ = 0` and pseudo-cost 0).
    pub fn masked(mut self, mask: ActionMask) -> Self {
        self.mask = mask;
        self
    }
    /// The expert's occupancy.
    pub fn expert(&self) -> &[f64] {
        &self.expert
    }
    fn check(&self, shape: Shape, lambda: &[f64], need_positive: bool) -> Result<(), UtilityError> {
        check_len(
            "kl-imitation",
            "the expert occupancy",
            shape.len(),
            self.expert.len(),
        )?;
        check_nonnegative("kl-imitation", shape, lambda)?;
        for (i, (&l, &e)) in lambda.iter().zip(&self.expert).enumerate() {
            let (state, action) = (i / shape.n_actions, Some(i % shape.n_actions));
            if !self.mask.allows(i) {
                continue;
            }
            if l > 0.0 && e <= 0.0 {
                return Err(UtilityError::Domain {
                    utility: "kl-imitation",
                    state,
                    action,
                    value: l,
                    reason: "λ has mass where the expert occupancy λ_E is 0 (infinite divergence)",
                });
            }
            if need_positive && l <= 0.0 {
                return Err(UtilityError::Domain {
                    utility: "kl-imitation",
                    state,
                    action,
                    value: l,
                    reason: "the pseudo-cost 1 + log(λ/λ_E) is -∞ where λ = 0",
                });
            }
        }
        Ok(())
    }
}

impl Utility for KlImitation {
    fn needs_interior_policy(&self) -> bool {
        true
    }
    fn name(&self) -> &'static str {
        "kl-imitation"
    }
    fn value(&self, shape: Shape, lambda: &[f64]) -> Result<f64, UtilityError> {
        self.check(shape, lambda, false)?;
        Ok(lambda
            .iter()
            .zip(&self.expert)
            .map(|(&l, &e)| if l > 0.0 { l * (l / e).ln() } else { 0.0 })
            .sum())
    }
    fn pseudo_cost(
        &self,
        shape: Shape,
        lambda: &[f64],
        out: &mut [f64],
    ) -> Result<(), UtilityError> {
        self.check(shape, lambda, true)?;
        for (i, ((o, &l), &e)) in out.iter_mut().zip(lambda).zip(&self.expert).enumerate() {
            *o = if self.mask.allows(i) {
                1.0 + (l / e).ln()
            } else {
                0.0
            };
        }
        Ok(())
    }
    fn is_convex(&self) -> bool {
        true
    }
    fn conic_form(&self) -> Option<ConicForm> {
        Some(ConicForm::KlImitation(self.expert.clone()))
    }
}
