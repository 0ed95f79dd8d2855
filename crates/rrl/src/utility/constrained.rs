use super::{check_len, ConicForm, Shape, Utility, UtilityError};

/// How constraints `⟨c_i, λ⟩ ≤ τ_i` enter the objective.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ConstraintForm {
    /// `−μ Σ_i log(τ_i − ⟨c_i, λ⟩)`; needs a strictly feasible point.
    LogBarrier,
    /// `(μ/2) Σ_i max(0, ⟨c_i, λ⟩ − τ_i)²`.
    QuadraticPenalty,
}

/// Robust constrained RL: `⟨c₀, λ⟩` plus a barrier or penalty on `⟨c_i, λ⟩ ≤ τ_i`.
#[derive(Clone, Debug)]
pub struct Constrained {
    objective: Vec<f64>,
    constraints: Vec<(Vec<f64>, f64)>,
    mu: f64,
    form: ConstraintForm,
}

impl Constrained {
    /// `⟨objective, λ⟩` with the constraints `(c_i, τ_i)` entering by `form` with weight `mu`.
    pub fn new(
        objective: Vec<f64>,
        constraints: Vec<(Vec<f64>, f64)>,
        mu: f64,
        form: ConstraintForm,
    ) -> Self {
        Constrained {
            objective,
            constraints,
            mu,
            form,
        }
    }
    fn slacks(&self, shape: Shape, lambda: &[f64]) -> Result<Vec<f64>, UtilityError> {
        let name = "constrained";
        check_len(
            name,
            "the objective cost",
            shape.len(),
            self.objective.len(),
        )?;
        check_len(name, "the occupancy", shape.len(), lambda.len())?;
        let mut out = Vec::with_capacity(self.constraints.len());
        for (index, (c, tau)) in self.constraints.iter().enumerate() {
            check_len(name, "a constraint cost", shape.len(), c.len())?;
            let slack = tau - c.iter().zip(lambda).map(|(a, b)| a * b).sum::<f64>();
            if self.form == ConstraintForm::LogBarrier && (slack <= 0.0 || slack.is_nan()) {
                return Err(UtilityError::Infeasible {
                    utility: name,
                    index,
                    slack,
                });
            }
            out.push(slack);
        }
        Ok(out)
    }
}

impl Utility for Constrained {
    fn name(&self) -> &'static str {
        "constrained"
    }
    fn value(&self, shape: Shape, lambda: &[f64]) -> Result<f64, UtilityError> {
        let slacks = self.slacks(shape, lambda)?;
        let base: f64 = self.objective.iter().zip(lambda).map(|(a, b)| a * b).sum();
        let extra: f64 = match self.form {
            ConstraintForm::LogBarrier => -self.mu * slacks.iter().map(|s| s.ln()).sum::<f64>(),
            ConstraintForm::QuadraticPenalty => {
                0.5 * self.mu * slacks.iter().map(|s| s.min(0.0).powi(2)).sum::<f64>()
            }
        };
        Ok(base + extra)
    }
    fn pseudo_cost(
        &self,
        shape: Shape,
        lambda: &[f64],
        out: &mut [f64],
    ) -> Result<(), UtilityError> {
        let slacks = self.slacks(shape, lambda)?;
        out.copy_from_slice(&self.objective);
        for ((c, _), s) in self.constraints.iter().zip(&slacks) {
            let w = match self.form {
                ConstraintForm::LogBarrier => self.mu / s,
                ConstraintForm::QuadraticPenalty => self.mu * (-s).max(0.0),
            };
            for (o, ci) in out.iter_mut().zip(c) {
                *o += w * ci;
            }
        }
        Ok(())
    }
    fn is_convex(&self) -> bool {
        self.mu >= 0.0
    }
    fn conic_form(&self) -> Option<ConicForm> {
        Some(ConicForm::Constrained {
            objective: self.objective.clone(),
            constraints: self.constraints.clone(),
            mu: self.mu,
            form: self.form,
        })
    }
}
