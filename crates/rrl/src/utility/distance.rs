use super::{check_len, ConicForm, Shape, Utility, UtilityError};

/// `f(λ) = ½‖λ − λ_E‖²`.
#[derive(Clone, Debug)]
pub struct Distance {
    target: Vec<f64>,
}

impl Distance {
    /// `½‖λ − target‖²`.
    pub fn new(target: Vec<f64>) -> Self {
        Distance { target }
    }
    fn check(&self, shape: Shape, lambda: &[f64]) -> Result<(), UtilityError> {
        check_len(
            "distance",
            "the target occupancy",
            shape.len(),
            self.target.len(),
        )?;
        check_len("distance", "the occupancy", shape.len(), lambda.len())
    }
}

impl Utility for Distance {
    fn name(&self) -> &'static str {
        "distance"
    }
    fn value(&self, shape: Shape, lambda: &[f64]) -> Result<f64, UtilityError> {
        self.check(shape, lambda)?;
        Ok(0.5
            * lambda
                .iter()
                .zip(&self.target)
                .map(|(l, t)| (l - t) * (l - t))
                .sum::<f64>())
    }
    fn pseudo_cost(
        &self,
        shape: Shape,
        lambda: &[f64],
        out: &mut [f64],
    ) -> Result<(), UtilityError> {
        self.check(shape, lambda)?;
        for ((o, l), t) in out.iter_mut().zip(lambda).zip(&self.target) {
            *o = l - t;
        }
        Ok(())
    }
    fn is_convex(&self) -> bool {
        true
    }
    fn conic_form(&self) -> Option<ConicForm> {
        Some(ConicForm::Distance(self.target.clone()))
    }
}
