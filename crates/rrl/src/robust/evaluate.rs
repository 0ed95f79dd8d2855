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
    /// What `kernel` is nature's response to, when an oracle gave it (`None` for the nominal
    /// start): the kernel can be let go and built again from it.
    pub response: Option<Response>,
}

/// What a kernel is nature's response to: one robust Bellman step of the policy with these
/// per-pair costs (and the utility's costs on transitions, when `transition`) at these
/// values. [`Response::kernel`] gives the kernel again, bit for bit.
#[derive(Clone, Debug)]
pub struct Response {
    /// The per-pair costs `r[s·A + a]` of the step (internal cost sense).
    pub cost: Vec<f64>,
    /// Whether the utility's costs on transitions were part of the step.
    pub transition: bool,
    /// The values the step responded to ([`super::PolicyValues::responds_to`]).
    pub values: Vec<f64>,
}

impl Response {
    /// The kernel again: nature's response (adversarial) for `pi` on `set`, with the costs on
    /// transitions `tc` of the utility that gave it.
    pub fn kernel(
        &self,
        mdp: &Mdp,
        set: &dyn RectangularSet,
        tc: Option<&TransitionCost>,
        pi: &[f64],
    ) -> Kernel {
        self.kernel_at(&self.cost, mdp, set, tc, pi)
    }

    /// [`Self::kernel`] with the per-pair costs given (equal to `cost`, which a caller that
    /// holds them elsewhere may have let go).
    pub fn kernel_at(
        &self,
        cost: &[f64],
        mdp: &Mdp,
        set: &dyn RectangularSet,
        tc: Option<&TransitionCost>,
        pi: &[f64],
    ) -> Kernel {
        let tc = tc.filter(|_| self.transition);
        respond_with(mdp, set, cost, tc, pi, &self.values)
    }
}

/// Nature's (adversarial) response to `values` for `pi` on `set`, with per-pair costs `cost`
/// and costs on transitions `tc`: [`RobustMdp::respond`] on that model, so the kernel a robust
/// policy evaluation with these costs reported for its [`super::PolicyValues::responds_to`].
pub fn respond_with(
    mdp: &Mdp,
    set: &dyn RectangularSet,
    cost: &[f64],
    tc: Option<&TransitionCost>,
    pi: &[f64],
    values: &[f64],
) -> Kernel {
    RobustMdp::with_costs(mdp, set, Nature::Adversarial, cost.to_vec(), tc).respond(
        pi,
        values,
        &mut BellmanWorkspace::default(),
    )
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
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(settings.seed);
    let mut ws = BellmanWorkspace::default();
    let mut lin = LinearEval::new(settings.eval.linear.clone());
    // A linear utility is exact from one start (one oracle call).
    let extra = if utility.linear_cost().is_some() {
        0
    } else {
        settings.extra_starts
    };
    let mut best: Option<RobustEvaluation> = None;
    // Whether the best kernel was let go (while later starts ran), to build again at the end.
    let mut best_let_go = false;
    let mut iterations = 0;
    let mut converged = true;
    for start in 0..=extra {
        // The nominal start is the nominal kernel itself, shared; the others are the oracle's
        // vertices for seeded random directions, each made when its turn comes (the same
        // directions, in the same order, as drawing them all first).
        let (mut xi, mut response) = if start == 0 {
            (nominal.clone(), None)
        } else {
            let dir: Vec<f64> = (0..shape.len())
                .map(|_| crate::model::generators::uniform(&mut rng) - 0.5)
                .collect();
            ev.release();
            let (xi, values) = linear_oracle(mdp, set, pi, &dir, None, &mut ws, &mut lin)?;
            lin.release_krylov();
            let response = Response {
                cost: dir,
                transition: false,
                values,
            };
            (xi, Some(response))
        };
        let mut e = ev.linearize(mdp.gamma(), mdp.initial(), &xi, pi, utility)?;
        let mut f = e.objective;
        let mut trace = vec![f];
        let mut stopped = false;
        // The oracle is a function of its cost (π, the set and the costs on transitions stay
        // the same): the cost that gave `xi` gives `xi` again, and `f` there.
        let tc = utility.transition_cost();
        // Whether the evaluator's last evaluation is the one at `xi` (reused, not repeated).
        let mut at_xi = true;
        // Whether `xi` (an oracle's kernel) was let go while the next oracle and evaluation
        // ran, to be built again from its response if it is kept.
        let mut xi_let_go = false;
        for _ in 0..settings.max_iterations {
            iterations += 1;
            // Linearize f; a cost on transitions is linear in (λ, ξ) jointly and stays as is.
            let mut r = e.pseudo_cost.clone();
            for (ri, c) in r.iter_mut().zip(&e.expected_cost) {
                *ri -= c;
            }
            let gave_xi =
                |p: &Response| (p.transition || tc.is_none()) && super::same_bits(&p.cost, &r);
            if response.as_ref().is_some_and(gave_xi) {
                stopped = true;
                break;
            }
            // The evaluator's buffers are freed while the oracle solves its own systems, and so
            // is `xi` when its response can build it again (only `f` and `e` are needed).
            ev.release();
            if response.is_some() {
                xi = nominal.clone();
                xi_let_go = true;
            }
            let (cand, values) = linear_oracle(mdp, set, pi, &r, tc, &mut ws, &mut lin)?;
            lin.release_krylov();
            let cand_response = Response {
                cost: r,
                transition: true,
                values,
            };
            let en = ev.linearize(mdp.gamma(), mdp.initial(), &cand, pi, utility)?;
            let fn_ = en.objective;
            if fn_ <= f + settings.tolerance * f.abs().max(1e-300) {
                at_xi = fn_ > f;
                if fn_ > f {
                    xi = cand;
                    xi_let_go = false;
                    response = Some(cand_response);
                    f = fn_;
                    trace.push(f);
                }
                stopped = true;
                break;
            }
            xi = cand;
            xi_let_go = false;
            response = Some(cand_response);
            f = fn_;
            trace.push(f);
            e = en;
        }
        converged &= stopped;
        // A kernel that an oracle gave goes while the other starts run (if it is the best so
        // far), and comes back from its response at the end.
        let goes = start < extra && response.is_some();
        if let (true, Some(r)) = (xi_let_go && (!at_xi || !goes), &response) {
            ev.release_krylov();
            xi = r.kernel(mdp, set, tc, pi);
        }
        let e = if at_xi {
            ev.last()
        } else {
            ev.linearize(mdp.gamma(), mdp.initial(), &xi, pi, utility)?
        };
        if best.as_ref().is_none_or(|b| e.objective > b.value) {
            best_let_go = goes;
            best = Some(RobustEvaluation {
                value: e.objective,
                occupancy: e.occupancy.clone(),
                kernel: if best_let_go { nominal.clone() } else { xi },
                trace,
                iterations: 0,
                status: crate::solve::Status::Converged,
                response,
            });
        }
    }
    let mut best = best.expect("at least the nominal start");
    drop(ev);
    if let (true, Some(r)) = (best_let_go, &best.response) {
        best.kernel = r.kernel(mdp, set, utility.transition_cost(), pi);
    }
    best.iterations = iterations;
    best.status = if converged {
        crate::solve::Status::Converged
    } else {
        crate::solve::Status::MaxIterations
    };
    Ok(best)
}

/// `argmax_ξ ⟨r + c_ξ, λ_{π,ξ}⟩` over the set: robust policy evaluation of `π` with cost `r`
/// per pair plus the costs `tc` on transitions; with the values the kernel responds to.
fn linear_oracle(
    mdp: &Mdp,
    set: &dyn RectangularSet,
    pi: &[f64],
    r: &[f64],
    tc: Option<&TransitionCost>,
    ws: &mut BellmanWorkspace,
    lin: &mut LinearEval,
) -> Result<(Kernel, Vec<f64>), EvalError> {
    let top = |c: &[f64]| c.iter().fold(0.0f64, |a, c| a.max(c.abs()));
    let scale = (top(r) + tc.map_or(0.0, |t| top(t.values()))) / (1.0 - mdp.gamma());
    let rm = RobustMdp::with_costs(mdp, set, Nature::Adversarial, r.to_vec(), tc);
    let pv = rm.policy_values(pi, 1e-13 * scale.max(1e-300), 1000, ws, lin)?;
    Ok((pv.kernel, pv.responds_to))
}
