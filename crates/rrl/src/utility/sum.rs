use super::{ConicForm, Shape, Utility, UtilityError};
use crate::model::TransitionCost;

/// `f(λ) = Σ_j w_j f_j(λ)` with `w_j ≥ 0`.
pub struct Sum {
    terms: Vec<(f64, Box<dyn Utility>)>,
    /// `Σ_j w_j c_j` over the terms' costs on transitions.
    transition: Option<TransitionCost>,
}

impl Sum {
    /// `Σ_i w_i f_i` from `(w_i, f_i)`; refuses no terms or a weight that is not finite.
    pub fn new(terms: Vec<(f64, Box<dyn Utility>)>) -> Result<Self, UtilityError> {
        for (j, (w, _)) in terms.iter().enumerate() {
            if !(w.is_finite() && *w >= 0.0) {
                return Err(UtilityError::Invalid {
                    utility: "sum",
                    message: format!("weight {j} is {w}; weights must be finite and non-negative"),
                });
            }
        }
        let mut transition: Option<TransitionCost> = None;
        for (w, u) in &terms {
            if let Some(c) = u.transition_cost() {
                transition = Some(match transition {
                    None => c.scaled(*w),
                    Some(t) => t.add_scaled(*w, c).ok_or_else(|| UtilityError::Invalid {
                        utility: "sum",
                        message: "terms carry costs on different transition patterns".into(),
                    })?,
                });
            }
        }
        Ok(Sum { terms, transition })
    }
}

impl Utility for Sum {
    fn name(&self) -> &'static str {
        "sum"
    }
    fn value(&self, shape: Shape, lambda: &[f64]) -> Result<f64, UtilityError> {
        let mut f = 0.0;
        for (w, u) in &self.terms {
            f += w * u.value(shape, lambda)?;
        }
        Ok(f)
    }
    fn pseudo_cost(
        &self,
        shape: Shape,
        lambda: &[f64],
        out: &mut [f64],
    ) -> Result<(), UtilityError> {
        out.fill(0.0);
        let mut tmp = vec![0.0; out.len()];
        for (w, u) in &self.terms {
            u.pseudo_cost(shape, lambda, &mut tmp)?;
            for (o, t) in out.iter_mut().zip(&tmp) {
                *o += w * t;
            }
        }
        Ok(())
    }
    fn is_convex(&self) -> bool {
        self.terms.iter().all(|(_, u)| u.is_convex())
    }
    fn transition_cost(&self) -> Option<&TransitionCost> {
        self.transition.as_ref()
    }
    fn needs_interior_policy(&self) -> bool {
        self.terms.iter().any(|(_, u)| u.needs_interior_policy())
    }
    fn conic_form(&self) -> Option<ConicForm> {
        let mut terms = Vec::new();
        for (w, u) in &self.terms {
            terms.push((*w, u.conic_form()?));
        }
        Some(ConicForm::Sum(terms))
    }
}
