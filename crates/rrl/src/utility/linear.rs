use super::{check_len, ConicForm, Shape, Utility, UtilityError};

/// `f(λ) = ⟨c, λ⟩`: plain and robust MDPs.
#[derive(Clone, Debug)]
pub struct Linear {
    cost: Vec<f64>,
}

impl Linear {
    /// `cost[s * n_actions + a]`, an internal cost (minimized).
    pub fn new(cost: Vec<f64>) -> Self {
        Linear { cost }
    }
    /// The cost `c[s·A + a]`.
    pub fn cost(&self) -> &[f64] {
        &self.cost
    }
}

impl Utility for Linear {
    fn name(&self) -> &'static str {
        "linear"
    }
    fn value(&self, shape: Shape, lambda: &[f64]) -> Result<f64, UtilityError> {
        check_len("linear", "the cost", shape.len(), self.cost.len())?;
        check_len("linear", "the occupancy", shape.len(), lambda.len())?;
        Ok(self.cost.iter().zip(lambda).map(|(c, l)| c * l).sum())
    }
    fn pseudo_cost(
        &self,
        shape: Shape,
        lambda: &[f64],
        out: &mut [f64],
    ) -> Result<(), UtilityError> {
        check_len("linear", "the cost", shape.len(), self.cost.len())?;
        check_len("linear", "the occupancy", shape.len(), lambda.len())?;
        out.copy_from_slice(&self.cost);
        Ok(())
    }
    fn is_convex(&self) -> bool {
        true
    }
    fn conic_form(&self) -> Option<ConicForm> {
        Some(ConicForm::Linear(self.cost.clone()))
    }
    fn linear_cost(&self) -> Option<&[f64]> {
        Some(&self.cost)
    }
}
