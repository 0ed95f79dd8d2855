//! Lagrangian dual bounds for separable utilities, fed by policy mirror descent: linear in the
//! model's size at every step, where the conic program's factorization is not (the occupancy
//! constraints of a random model fill its sparse factor in to a dense state-by-state block).
//!
//! For `f(λ) = ⟨c, λ⟩ + w φ(λ)` with `φ` a sum of terms of one state or one pair (state
//! entropy, state-action entropy, KL to an expert occupancy, squared distance), the Lagrangian
//! of `min f(λ)` over the occupancy polytope `{λ ≥ 0 : Σ_a λ(s',a) − γ Σ p(s'|s,a) λ(s,a) =
//! m ρ(s')}` with multipliers `v` is minimized over `λ ≥ 0` in closed form:
//!
//! `g(v) = m ρᵀv − w φ*((u − c)/w)`, `u(s,a) = v(s) − γ Σ_{s'} p(s'|s,a) v(s')`,
//!
//! with `φ*` the convex conjugate of `φ` on `λ ≥ 0` (offered actions only). Every `v` gives
//! `g(v) ≤ min f` (weak duality), so the bound is valid whatever the `v`; it is tight at the
//! values `V^r` of the optimal policy for its own pseudo-cost `r = ∇f(λ*)`. Mirror descent
//! (`π ← π e^{−η (Q^r − V^r)}`, normalized per state, `η` multiplied by 1.25 after a step that
//! lowers `f` and by 0.5 after one that does not) brings the policy there; each evaluation's `V^r` is a
//! candidate `v`, and the gap `f(λ_π) − max g(v)` is the certificate of the bound.

use crate::eval::{EvalSettings, Evaluator};
use crate::model::{Kernel, Mdp};
use crate::solve::Status;
use crate::utility::{ConicForm, Shape, Utility};

use super::{CertifyError, LowerBound};

/// The nonlinear part `φ` of a [`Separable`] utility.
#[derive(Clone, Copy, Debug)]
enum Part<'f> {
    /// `Σ_s λ(s) log λ(s)`.
    StateEntropy,
    /// `Σ λ(s,a) log λ(s,a)`.
    StateActionEntropy,
    /// `Σ λ log(λ/λ_E)` (`λ = 0` where `λ_E = 0`).
    Kl(&'f [f64]),
    /// `½‖λ − t‖²`.
    Distance(&'f [f64]),
}

/// `f(λ) = ⟨c, λ⟩ + w φ(λ)`, `w > 0`, `φ` one separable part.
#[derive(Debug)]
pub(super) struct Separable<'f> {
    cost: Vec<f64>,
    weight: f64,
    part: Part<'f>,
}

impl<'f> Separable<'f> {
    /// The form as `⟨c, λ⟩ + w φ(λ)`, or `None` when it is not one (linear alone, two
    /// different nonlinear parts, or a part without a closed-form conjugate).
    pub(super) fn of(form: &'f ConicForm, len: usize) -> Option<Self> {
        let mut cost = vec![0.0; len];
        let mut part = None;
        collect(form, 1.0, &mut cost, &mut part)?;
        let (weight, part) = part?;
        (weight > 0.0 && weight.is_finite()).then_some(Separable { cost, weight, part })
    }
}

/// Adds `weight · form` to `cost` (linear terms) and `part` (the one nonlinear term).
fn collect<'f>(
    form: &'f ConicForm,
    weight: f64,
    cost: &mut [f64],
    part: &mut Option<(f64, Part<'f>)>,
) -> Option<()> {
    let mut nonlinear = |p: Part<'f>| -> Option<()> {
        if weight == 0.0 {
            return Some(());
        }
        match part {
            None => *part = Some((weight, p)),
            // The same entropy twice adds its weights; any other pair has no closed form.
            Some((w, Part::StateEntropy)) if matches!(p, Part::StateEntropy) => *w += weight,
            Some((w, Part::StateActionEntropy)) if matches!(p, Part::StateActionEntropy) => {
                *w += weight
            }
            Some(_) => return None,
        }
        Some(())
    };
    match form {
        ConicForm::Linear(c) => {
            if c.len() != cost.len() {
                return None;
            }
            cost.iter_mut().zip(c).for_each(|(t, c)| *t += weight * c);
            Some(())
        }
        ConicForm::StateEntropy => nonlinear(Part::StateEntropy),
        ConicForm::StateActionEntropy => nonlinear(Part::StateActionEntropy),
        ConicForm::KlImitation(e) if e.len() == cost.len() => nonlinear(Part::Kl(e)),
        ConicForm::Distance(t) if t.len() == cost.len() => nonlinear(Part::Distance(t)),
        ConicForm::Sum(terms) => {
            for (w, f) in terms {
                collect(f, weight * w, cost, part)?;
            }
            Some(())
        }
        _ => None,
    }
}

/// `g(v)`, the Lagrangian dual of `min f` over the occupancy polytope of `kernel` (mass
/// `mass`), at multipliers `v`: a lower bound on `min f` for every `v` (`−∞` where it
/// overflows).
pub(super) fn dual_value(
    mdp: &Mdp,
    kernel: &Kernel,
    sep: &Separable<'_>,
    mass: f64,
    v: &[f64],
) -> f64 {
    let (ns, na) = (mdp.n_states(), mdp.n_actions());
    let (p, vals) = (kernel.pattern(), kernel.values());
    let cols = p.cols();
    let (g, w) = (mdp.gamma(), sep.weight);
    // Σ φ*(y) over the terms, y = (u − c)/w.
    let mut conj = 0.0;
    for s in 0..ns {
        let mut top = f64::NEG_INFINITY;
        for a in 0..na {
            let k = s * na + a;
            if !mdp.is_available(s, a) {
                // λ(s,a) = 0: the distance's term is ½ t², the others' 0.
                if let Part::Distance(t) = sep.part {
                    conj -= 0.5 * t[k] * t[k];
                }
                continue;
            }
            let pv: f64 = p.row(s, a).map(|j| vals[j] * v[cols[j] as usize]).sum();
            let y = (v[s] - g * pv - sep.cost[k]) / w;
            match sep.part {
                Part::StateEntropy => top = top.max(y),
                // sup_{x ≥ 0} x y − x log x = e^{y−1}.
                Part::StateActionEntropy => conj += (y - 1.0).exp(),
                Part::Kl(e) => {
                    if e[k] > 0.0 {
                        conj += e[k] * (y - 1.0).exp();
                    }
                }
                // sup_{x ≥ 0} x y − ½(x − t)²: at x = t + y if positive, else x = 0.
                Part::Distance(t) => {
                    conj += if t[k] + y > 0.0 {
                        y * t[k] + 0.5 * y * y
                    } else {
                        -0.5 * t[k] * t[k]
                    }
                }
            }
        }
        if let Part::StateEntropy = sep.part {
            // The state's mass goes to its best offered action: sup = e^{max_a y − 1}.
            conj += (top - 1.0).exp();
        }
    }
    let rho_v: f64 = mdp.initial().iter().zip(v).map(|(r, v)| r * v).sum();
    let value = mass * rho_v - w * conj;
    if value.is_nan() {
        f64::NEG_INFINITY
    } else {
        value
    }
}

/// `min_π f(λ_{π,ξ})` for a separable `f` at `kernel`: policy mirror descent from the uniform
/// policy, bounded below by the dual at each evaluation's values `V^r`. `Converged` when the
/// gap `f − g` is at most `tolerance · max(1, |f|)`; `MaxIterations` after `max_evaluations`
/// exact evaluations, `Stalled` when no step lowers `f` any more (its rounding is reached).
/// The bound is valid whatever the status, only weaker.
pub(super) fn mirror_descent(
    mdp: &Mdp,
    kernel: &Kernel,
    utility: &dyn Utility,
    eval: &EvalSettings,
    sep: &Separable<'_>,
    tolerance: f64,
    max_evaluations: usize,
) -> Result<LowerBound, CertifyError> {
    let (ns, na) = (mdp.n_states(), mdp.n_actions());
    let shape = Shape::new(ns, na);
    let (g, rho) = (mdp.gamma(), mdp.initial());
    let mass = eval.occupancy.scale(g);
    let mut ev = Evaluator::new(shape, eval.clone());
    // From the uniform policy, or the expert's own for KL imitation (zero where it is, as `f`
    // requires; mirror descent keeps zeros).
    let mut pi = match sep.part {
        Part::Kl(e) => super::policy_from(mdp, e),
        _ => mdp.action_mask().uniform(shape),
    };
    let mut trial = pi.clone();
    // Q^r − V^r at the current policy.
    let advantage = |e: &crate::eval::Evaluation, out: &mut Vec<f64>| {
        out.clear();
        out.extend((0..ns * na).map(|k| e.q[k] - e.v[k / na]));
    };
    let e = ev.evaluate(g, rho, kernel, &pi, utility)?;
    let mut f = e.objective;
    let mut lower = dual_value(mdp, kernel, sep, mass, &e.v);
    let mut adv = Vec::with_capacity(ns * na);
    advantage(e, &mut adv);
    // The first step moves each policy entry by at most a factor e.
    let top = adv.iter().fold(0.0f64, |m, a| m.max(a.abs()));
    let first = if top > 0.0 { 1.0 / top } else { 1.0 };
    let mut eta = first;
    let mut evaluations = 1;
    let status = loop {
        if f - lower <= tolerance * f.abs().max(1.0) {
            break Status::Converged;
        }
        if evaluations >= max_evaluations {
            break Status::MaxIterations;
        }
        if eta < 1e-12 * first {
            break Status::Stalled;
        }
        for s in 0..ns {
            let ok = |a: usize| mdp.is_available(s, a);
            // Shifted by the smallest advantage in the policy's support: no overflow.
            let low = (0..na)
                .filter(|&a| ok(a) && pi[s * na + a] > 0.0)
                .map(|a| adv[s * na + a])
                .fold(f64::INFINITY, f64::min);
            let mut total = 0.0;
            for a in 0..na {
                let k = s * na + a;
                trial[k] = if ok(a) {
                    pi[k] * (-eta * (adv[k] - low)).exp()
                } else {
                    0.0
                };
                total += trial[k];
            }
            trial[s * na..(s + 1) * na]
                .iter_mut()
                .for_each(|x| *x /= total);
        }
        let e = ev.evaluate(g, rho, kernel, &trial, utility)?;
        evaluations += 1;
        // Every evaluation's values are multipliers: the bound may rise even when f does not
        // fall.
        lower = lower.max(dual_value(mdp, kernel, sep, mass, &e.v));
        if e.objective <= f {
            f = e.objective;
            advantage(e, &mut adv);
            std::mem::swap(&mut pi, &mut trial);
            eta *= 1.25;
        } else {
            eta *= 0.5;
        }
    };
    let (primal, occupancy) = ev.objective(g, rho, kernel, &pi, utility)?;
    let gap = primal - lower;
    Ok(LowerBound {
        value: lower.min(primal),
        primal,
        policy: pi,
        occupancy,
        method: format!(
            "lagrangian dual with mirror descent ({evaluations} evaluations, own gap {gap:.2e})"
        ),
        status,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::OccupancyMode;
    use crate::model::generators;
    use crate::utility::{Distance, KlImitation, StateActionEntropy, StateEntropy, Sum};
    use std::sync::Arc;

    /// The model with actions (2, 1) and (7, 0) taken away.
    fn with_two_unavailable(m: &Mdp) -> Mdp {
        let (ns, na) = (m.n_states(), m.n_actions());
        let mut b = crate::model::MdpBuilder::new(ns, na, crate::model::Sense::Cost)
            .gamma(m.gamma())
            .initial(m.initial().to_vec());
        let (p, vals) = (m.kernel().pattern(), m.kernel().values());
        for s in 0..ns {
            for a in 0..na {
                if (s, a) == (2, 1) || (s, a) == (7, 0) {
                    b.mark_unavailable(s, a);
                    continue;
                }
                for j in p.row(s, a) {
                    b.add_transition(s, a, p.cols()[j] as usize, vals[j]);
                }
                b.set_cost(s, a, m.cost()[s * na + a]);
            }
        }
        let out = b.build().unwrap();
        assert!(!out.is_available(2, 1) && !out.is_available(7, 0) && out.is_available(2, 0));
        out
    }

    /// Small problems with each separable part, linear terms beside them, an unavailable
    /// action and both occupancy conventions: `(name, model, utility, settings)`.
    fn cases() -> Vec<(String, Mdp, Arc<dyn Utility>, EvalSettings)> {
        let mut out = Vec::new();
        for occupancy in [OccupancyMode::Unnormalized, OccupancyMode::Normalized] {
            let eval = EvalSettings {
                occupancy,
                ..EvalSettings::default()
            };
            let mdp = with_two_unavailable(&generators::garnet(12, 3, 4, 0.9, 5));
            let shape = Shape::new(12, 3);
            // An expert: the occupancy of a fixed stochastic policy in another model (every
            // pair visited; not an occupancy of this one).
            let pi: Vec<f64> = (0..36).map(|k| [0.6, 0.3, 0.1][k % 3]).collect();
            let other = generators::garnet(12, 3, 4, 0.9, 6);
            let expert = Evaluator::new(shape, eval.clone())
                .objective(0.9, other.initial(), other.kernel(), &pi, &StateEntropy)
                .unwrap()
                .1;
            let target: Vec<f64> = expert.iter().map(|x| 1.5 * x).collect();
            let cost: Vec<f64> = (0..36).map(|k| ((k * 7) % 5) as f64 * 0.3).collect();
            let utilities: Vec<(&str, Arc<dyn Utility>)> = vec![
                ("state entropy", Arc::new(StateEntropy)),
                ("state-action entropy", Arc::new(StateActionEntropy::new())),
                ("kl imitation", Arc::new(KlImitation::new(expert.clone()))),
                ("distance", Arc::new(Distance::new(target))),
                (
                    "state entropy and a cost",
                    Arc::new(
                        Sum::new(vec![
                            (0.5, Box::new(StateEntropy) as Box<dyn Utility>),
                            (2.0, Box::new(crate::utility::Linear::new(cost))),
                        ])
                        .unwrap(),
                    ),
                ),
            ];
            for (name, u) in utilities {
                out.push((
                    format!("{name}, {occupancy:?}"),
                    mdp.clone(),
                    u,
                    eval.clone(),
                ));
            }
        }
        out
    }

    /// The dual at the conic program's own multipliers of the flow rows equals the program's
    /// optimum (clarabel, an independent solver): each part's conjugate and the linear terms
    /// are those of the program.
    #[test]
    fn the_dual_at_the_conic_multipliers_is_the_conic_optimum() {
        for (name, mdp, u, eval) in cases() {
            let form = super::super::form_at(u.as_ref(), mdp.kernel()).unwrap();
            let sep = Separable::of(&form, 36).expect(&name);
            let solved = super::super::conic_program(&mdp, mdp.kernel(), &eval, &form).unwrap();
            // clarabel's rows are b − A x ∈ K with multipliers z: v = −z on the flow rows.
            let v: Vec<f64> = solved.z[..12].iter().map(|z| -z).collect();
            let mass = eval.occupancy.scale(mdp.gamma());
            let g = dual_value(&mdp, mdp.kernel(), &sep, mass, &v);
            let scale = solved.primal.abs().max(1.0);
            assert!(
                (g - solved.primal).abs() <= 1e-6 * scale,
                "{name}: dual {g} at clarabel's multipliers, clarabel's optimum {}",
                solved.primal
            );
        }
    }

    /// Mirror descent's bound is below the conic optimum and its policy's `f` above it (weak
    /// duality), and both meet it to the tolerance asked.
    #[test]
    fn mirror_descent_meets_the_conic_program() {
        for (name, mdp, u, eval) in cases() {
            let form = super::super::form_at(u.as_ref(), mdp.kernel()).unwrap();
            let sep = Separable::of(&form, 36).unwrap();
            let conic =
                super::super::conic_bound(&mdp, mdp.kernel(), u.as_ref(), &eval, &form).unwrap();
            let md =
                mirror_descent(&mdp, mdp.kernel(), u.as_ref(), &eval, &sep, 1e-8, 20_000).unwrap();
            eprintln!(
                "{name}: {} {:?} vs conic {}",
                md.method, md.status, conic.value
            );
            let scale = conic.primal.abs().max(1.0);
            // The dual's gap shrinks like the square root of the primal's: near the primal's
            // rounding it stalls rather than reach 1e-9.
            assert!(
                matches!(md.status, Status::Converged | Status::Stalled),
                "{name}: {:?} {}",
                md.status,
                md.method
            );
            assert!(
                md.value <= conic.primal + 1e-9 * scale && md.primal >= conic.value - 1e-9 * scale,
                "{name}: mirror descent {} / {}, conic {} / {}",
                md.value,
                md.primal,
                conic.value,
                conic.primal
            );
            assert!(
                (md.value - conic.value).abs() <= 1e-6 * scale,
                "{name}: {} vs {}",
                md.value,
                conic.value
            );
        }
    }

    /// Forms without a closed-form dual are refused (the caller uses Frank-Wolfe).
    #[test]
    fn only_separable_forms_have_a_dual() {
        let n = 6;
        let lin = ConicForm::Linear(vec![1.0; n]);
        assert!(Separable::of(&lin, n).is_none());
        let two = ConicForm::Sum(vec![
            (1.0, ConicForm::StateEntropy),
            (1.0, ConicForm::Distance(vec![0.0; n])),
        ]);
        assert!(Separable::of(&two, n).is_none());
        let reg = ConicForm::EntropyRegularized {
            cost: vec![0.0; n],
            mu: 0.1,
        };
        assert!(Separable::of(&reg, n).is_none());
        let twice = ConicForm::Sum(vec![
            (1.0, ConicForm::StateEntropy),
            (2.0, ConicForm::StateEntropy),
        ]);
        assert_eq!(Separable::of(&twice, n).unwrap().weight, 3.0);
    }
}
