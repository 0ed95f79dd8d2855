//! Strictly feasible starts for log-barrier constraints (SPEC §4).
//!
//! The barrier `−μ Σ_i log(τ_i − ⟨c_i, λ⟩)` of a robust problem is finite only where every
//! kernel of the set keeps every constraint strict: `g_i(π) = max_ξ ⟨c_i, λ_{π,ξ}⟩ < τ_i`,
//! computed exactly by robust policy evaluation with cost `c_i`. When the start violates a
//! constraint, robust DP on that constraint's cost finds `min_π g_i(π)` and its policy: if the
//! minimum reaches `τ_i` no policy is strictly feasible (the problem is infeasible); otherwise
//! the start moves towards that policy until every constraint is strict.

use super::robust_dp::{solve as dp_solve, DpMethod, DpSettings};
use super::SolveError;
use crate::ambiguity::RectangularSet;
use crate::eval::{EvalSettings, LinearSettings};
use crate::model::Mdp;
use crate::robust::{BellmanWorkspace, LinearEval, Nature, RobustMdp};
use crate::utility::{ConicForm, ConstraintForm, Utility};

/// Where a barrier-constrained solve starts.
#[derive(Clone, Debug)]
pub enum Start {
    /// The given start is strictly feasible (or the utility has no barrier).
    AsGiven,
    /// A strictly feasible policy found from the constraints, with what was done.
    Found {
        /// The policy.
        policy: Vec<f64>,
        /// How it was found.
        note: String,
    },
    /// No policy keeps constraint `index` strict: `value = min_π g_i(π) ≥ τ_i` (internal
    /// sense, in the utility's occupancy convention), attained by `policy`.
    Infeasible {
        /// Which constraint (0-based).
        index: usize,
        /// The value given.
        value: f64,
        /// Its threshold.
        threshold: f64,
        /// The policy.
        policy: Vec<f64>,
    },
    /// Every constraint can be kept strict on its own, but no start found keeps them all.
    NotFound {
        /// How it was found.
        note: String,
    },
}

/// The barrier constraints `(c_i, τ_i)` of a utility, if it has a log barrier.
fn barrier_constraints(utility: &dyn Utility) -> Option<Vec<(Vec<f64>, f64)>> {
    match utility.conic_form()? {
        ConicForm::Constrained {
            constraints,
            form: ConstraintForm::LogBarrier,
            ..
        } => Some(constraints),
        _ => None,
    }
}

/// `g_i(π) = max_ξ ⟨c_i, λ_{π,ξ}⟩` for every constraint (internal sense, the utility's
/// convention).
fn robust_constraint_values(
    mdp: &Mdp,
    set: &dyn RectangularSet,
    constraints: &[(Vec<f64>, f64)],
    scale: f64,
    linear: &LinearSettings,
    pi: &[f64],
) -> Result<Vec<f64>, SolveError> {
    let mut out = Vec::with_capacity(constraints.len());
    for (c, _) in constraints {
        let rm = RobustMdp::with_costs(mdp, set, Nature::Adversarial, c.clone(), None);
        let top = c.iter().fold(1.0f64, |a, x| a.max(x.abs())) / (1.0 - mdp.gamma());
        let v = rm
            .policy_values(
                pi,
                1e-12 * top,
                10_000,
                &mut BellmanWorkspace::default(),
                &mut LinearEval::new(linear.clone()),
            )?
            .values;
        let rho_v: f64 = mdp.initial().iter().zip(&v).map(|(a, b)| a * b).sum();
        out.push(scale * rho_v);
    }
    Ok(out)
}

/// A strictly feasible start for the utility's log-barrier constraints, from `start` (a
/// policy `π[s][a]`). See the module documentation.
pub fn barrier_start(
    mdp: &Mdp,
    set: &dyn RectangularSet,
    utility: &dyn Utility,
    eval: &EvalSettings,
    start: &[f64],
) -> Result<Start, SolveError> {
    let Some(cons) = barrier_constraints(utility) else {
        return Ok(Start::AsGiven);
    };
    let scale = eval.occupancy.scale(mdp.gamma());
    let strict = |pi: &[f64]| -> Result<bool, SolveError> {
        let g = robust_constraint_values(mdp, set, &cons, scale, &eval.linear, pi)?;
        Ok(g.iter().zip(&cons).all(|(gi, (_, tau))| gi < tau))
    };
    if strict(start)? {
        return Ok(Start::AsGiven);
    }
    let mut tried = Vec::new();
    for (i, (c, tau)) in cons.iter().enumerate() {
        let settings = DpSettings {
            method: DpMethod::PartialPolicyIteration,
            tolerance: 1e-10,
            ..DpSettings::default()
        };
        let rm = RobustMdp::with_costs(mdp, set, Nature::Adversarial, c.clone(), None);
        let r = dp_solve(rm, settings)?;
        // The DP reports values in the model's sense; the constraint cost is internal.
        let value = scale * mdp.sense().sign() * r.objective;
        if value >= *tau {
            return Ok(Start::Infeasible {
                index: i,
                value,
                threshold: *tau,
                policy: r.policy,
            });
        }
        // Move from the start towards the DP policy until every constraint is strict.
        for t in [0.5, 0.75, 0.875, 0.9375, 0.96875, 1.0] {
            let mix: Vec<f64> = start
                .iter()
                .zip(&r.policy)
                .map(|(a, b)| (1.0 - t) * a + t * b)
                .collect();
            if strict(&mix)? {
                let note = format!(
                    "the start violated a constraint; strictly feasible start found by robust DP on constraint {i} (its smallest robust value {value:.6e} < τ = {tau:.6e}), mixed with the start at weight {t}"
                );
                return Ok(Start::Found { policy: mix, note });
            }
        }
        tried.push(i);
    }
    Ok(Start::NotFound {
        note: format!(
            "every constraint can be kept strict on its own (robust DP on constraints {tried:?}), but no start found keeps all of them strict; give one with [policy] start"
        ),
    })
}
