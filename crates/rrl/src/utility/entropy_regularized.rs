use super::{check_len, check_nonnegative, ConicForm, Shape, Utility, UtilityError};
use crate::model::ActionMask;

/// Entropy-regularized cost: `f(λ) = Σ λ(s,a)[c(s,a) + μ log(λ(s,a)/λ(s))]`, whose pseudo-cost is
/// `c(s,a) + μ log π(a|s)`.
#[derive(Clone, Debug)]
pub struct EntropyRegularized {
    cost: Vec<f64>,
    mu: f64,
    mask: ActionMask,
}

impl EntropyRegularized {
    /// `⟨cost, λ⟩` plus `mu` times the negative policy entropy.
    pub fn new(cost: Vec<f64>, mu: f64) -> Self {
        EntropyRegularized {
            cost,
            mu,
            mask: ActionMask::default(),
        }
    }
    /// Over the offered actions only (the others have `λ = 0` and pseudo-cost 0).
    pub fn masked(mut self, mask: ActionMask) -> Self {
        self.mask = mask;
        self
    }
    fn check(&self, shape: Shape, lambda: &[f64], need_positive: bool) -> Result<(), UtilityError> {
        check_len(
            "entropy-regularized",
            "the cost",
            shape.len(),
            self.cost.len(),
        )?;
        check_nonnegative("entropy-regularized", shape, lambda)?;
        if !(self.mu.is_finite() && self.mu >= 0.0) {
            return Err(UtilityError::Invalid {
                utility: "entropy-regularized",
                message: format!("mu = {} must be finite and non-negative", self.mu),
            });
        }
        for (i, &l) in lambda.iter().enumerate() {
            let s = i / shape.n_actions;
            let ls: f64 = lambda[s * shape.n_actions..(s + 1) * shape.n_actions]
                .iter()
                .sum();
            if !self.mask.allows(i) {
                continue;
            }
            if (need_positive && l <= 0.0 && self.mu > 0.0) || ls <= 0.0 {
                return Err(UtilityError::Domain {
                    utility: "entropy-regularized",
                    state: s,
                    action: Some(i % shape.n_actions),
                    value: l,
                    reason: "the pseudo-cost μ log π(a|s) is -∞ where λ(s,a) = 0",
                });
            }
        }
        Ok(())
    }
}

impl Utility for EntropyRegularized {
    fn needs_interior_policy(&self) -> bool {
        true
    }
    fn name(&self) -> &'static str {
        "entropy-regularized"
    }
    fn value(&self, shape: Shape, lambda: &[f64]) -> Result<f64, UtilityError> {
        self.check(shape, lambda, false)?;
        let mut f = 0.0;
        for (s, row) in lambda.chunks(shape.n_actions).enumerate() {
            let ls: f64 = row.iter().sum();
            for (a, &l) in row.iter().enumerate() {
                f += l * self.cost[s * shape.n_actions + a];
                if l > 0.0 {
                    f += self.mu * l * (l / ls).ln();
                }
            }
        }
        Ok(f)
    }
    fn pseudo_cost(
        &self,
        shape: Shape,
        lambda: &[f64],
        out: &mut [f64],
    ) -> Result<(), UtilityError> {
        self.check(shape, lambda, true)?;
        for (s, row) in lambda.chunks(shape.n_actions).enumerate() {
            let ls: f64 = row.iter().sum();
            for (a, &l) in row.iter().enumerate() {
                let i = s * shape.n_actions + a;
                if !self.mask.allows(i) {
                    out[i] = 0.0;
                    continue;
                }
                let ent = if self.mu > 0.0 {
                    self.mu * (l / ls).ln()
                } else {
                    0.0
                };
                out[i] = self.cost[i] + ent;
            }
        }
        Ok(())
    }
    fn is_convex(&self) -> bool {
        true
    }
    fn conic_form(&self) -> Option<ConicForm> {
        Some(ConicForm::EntropyRegularized {
            cost: self.cost.clone(),
            mu: self.mu,
        })
    }
}
