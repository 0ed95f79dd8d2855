//! Robust evaluation of a fixed policy for a convex utility (SPEC §9):
//! `Φ(π) = max_{ξ∈Ξ} f(λ_{π,ξ})` by successive linearization. With `r = ∇f(λ_{π,ξ_k})`,
//! `ξ_{k+1} = argmax_ξ ⟨r, λ_{π,ξ}⟩` is a robust policy evaluation with cost `r` (exact, by the
//! set's oracle); convexity gives `f(λ_{k+1}) ≥ f(λ_k) + ⟨r, λ_{k+1} − λ_k⟩ ≥ f(λ_k)`, so the
//! iterates never decrease `f`. Several starts (the nominal kernel and oracle vertices for
//! seeded random directions) guard against a poor stationary point; the best is returned.
//! For a linear utility one step is exact.

use rand::SeedableRng;

use super::{BellmanWorkspace, LinearEval, Nature, RobustMdp};
use crate::ambiguity::RectangularSet;
use crate::eval::{EvalError, EvalSettings, Evaluator};
use crate::model::{Kernel, Mdp, TransitionCost};
use crate::utility::{Shape, Utility};

/// Settings of [`robust_evaluate`].
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RobustEvalSettings {
    /// Linearization steps per start at most (default 200).
    pub max_iterations: usize,
    /// Stop a start when `f` rises by less than this, relative (default 1e-12).
    pub tolerance: f64,
    /// Starts besides the nominal kernel (default 3).
    pub extra_starts: usize,
    /// Seed of the random streams.
    pub seed: u64,
    /// Exact-evaluation settings.
    pub eval: EvalSettings,
}

impl Default for RobustEvalSettings {
    fn default() -> Self {
        RobustEvalSettings {
            max_iterations: 200,
            tolerance: 1e-12,
            extra_starts: 3,
            seed: 0,
            eval: EvalSettings::default(),
        }
    }
}

/// The worst case found for a policy.
#[derive(Clone, Debug)]
pub struct RobustEvaluation {
    /// `f(λ_{π,ξ*})` (internal cost sense).
    pub value: f64,
    /// The kernel.
    pub kernel: Kernel,
    /// The occupancy λ[s·A + a].
    pub occupancy: Vec<f64>,
    /// `f` along the best start's iterates (nondecreasing).
    pub trace: Vec<f64>,
    /// Linearization steps over all starts.
    pub iterations: usize,
    /// `Converged` when every start stopped on its tolerance, `MaxIterations` when some start
    /// hit the step limit.
    pub status: crate::solve::Status,
}

/// `Φ(π)` by successive linearization; see the module documentation.
pub fn robust_evaluate(
    mdp: &Mdp,
    set: &dyn RectangularSet,
    utility: &dyn Utility,
    pi: &[f64],
    settings: &RobustEvalSettings,
) -> Result<RobustEvaluation, EvalError> {
    let shape = Shape::new(mdp.n_states(), mdp.n_actions());
    let mut ev = Evaluator::new(shape, settings.eval.clone());
    let nominal = set.nominal().clone();
    // The nominal start is the nominal kernel itself, shared.
    let mut starts = vec![nominal.clone()];
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(settings.seed);
    let mut ws = BellmanWorkspace::default();
    let mut lin = LinearEval::new(settings.eval.linear.clone());
    // A linear utility is exact from one start (one oracle call).
    let extra = if utility.linear_cost().is_some() {
        0
    } else {
        settings.extra_starts
    };
    for _ in 0..extra {
        let dir: Vec<f64> = (0..shape.len())
            .map(|_| crate::model::generators::uniform(&mut rng) - 0.5)
            .collect();
        starts.push(linear_oracle(mdp, set, pi, dir, None, &mut ws, &mut lin)?);
    }
    let mut best: Option<RobustEvaluation> = None;
    let mut iterations = 0;
    let mut converged = true;
    for mut xi in starts {
        let mut e = ev.evaluate(mdp.gamma(), mdp.initial(), &xi, pi, utility)?;
        let mut f = e.objective;
        let mut trace = vec![f];
        let mut stopped = false;
        for _ in 0..settings.max_iterations {
            iterations += 1;
            // Linearize f; a cost on transitions is linear in (λ, ξ) jointly and stays as is.
            let mut r = e.pseudo_cost.clone();
            for (ri, c) in r.iter_mut().zip(&e.expected_cost) {
                *ri -= c;
            }
            let tc = utility.transition_cost();
            let cand = linear_oracle(mdp, set, pi, r, tc, &mut ws, &mut lin)?;
            let en = ev.evaluate(mdp.gamma(), mdp.initial(), &cand, pi, utility)?;
            let fn_ = en.objective;
            if fn_ <= f + settings.tolerance * f.abs().max(1e-300) {
                if fn_ > f {
                    xi = cand;
                    f = fn_;
                    trace.push(f);
                }
                stopped = true;
                break;
            }
            xi = cand;
            f = fn_;
            trace.push(f);
            e = ev.evaluate(mdp.gamma(), mdp.initial(), &xi, pi, utility)?;
        }
        converged &= stopped;
        let e = ev.evaluate(mdp.gamma(), mdp.initial(), &xi, pi, utility)?;
        if best.as_ref().is_none_or(|b| e.objective > b.value) {
            best = Some(RobustEvaluation {
                value: e.objective,
                occupancy: e.occupancy.clone(),
                kernel: xi,
                trace,
                iterations: 0,
                status: crate::solve::Status::Converged,
            });
        }
    }
    let mut best = best.expect("at least the nominal start");
    best.iterations = iterations;
    best.status = if converged {
        crate::solve::Status::Converged
    } else {
        crate::solve::Status::MaxIterations
    };
    Ok(best)
}

/// `argmax_ξ ⟨r + c_ξ, λ_{π,ξ}⟩` over the set: robust policy evaluation of `π` with cost `r`
/// per pair plus the costs `tc` on transitions.
fn linear_oracle(
    mdp: &Mdp,
    set: &dyn RectangularSet,
    pi: &[f64],
    r: Vec<f64>,
    tc: Option<&TransitionCost>,
    ws: &mut BellmanWorkspace,
    lin: &mut LinearEval,
) -> Result<Kernel, EvalError> {
    let top = |c: &[f64]| c.iter().fold(0.0f64, |a, c| a.max(c.abs()));
    let scale = (top(&r) + tc.map_or(0.0, |t| top(t.values()))) / (1.0 - mdp.gamma());
    let rm = RobustMdp::with_costs(mdp, set, Nature::Adversarial, r, tc);
    Ok(rm
        .policy_values(pi, 1e-13 * scale.max(1e-300), 1000, ws, lin)?
        .kernel)
}
