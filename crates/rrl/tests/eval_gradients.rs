//! Theorem-1 gradients against central finite differences, for every utility × policy
//! parameterization × kernel parameterization (SPEC §5), costs on transitions included.

mod common;

use std::sync::Arc;

use common::*;
use rrl::eval::{EvalSettings, Evaluator, OccupancyMode, Problem};
use rrl::kernel::{DirectKernel, KernelParameterization, Mixture};
use rrl::model::{Kernel, TransitionCost as TransitionCostModel};
use rrl::policy::{Direct, LogLinear, PolicyParameterization, Softmax};
use rrl::utility::*;

const NS: usize = 5;
const NA: usize = 3;
const GAMMA: f64 = 0.9;

/// Occupancy of the nominal kernel under a random policy: a reference point for utilities.
fn reference_occupancy(mdp: &rrl::model::Mdp, seed: u64, mode: OccupancyMode) -> Vec<f64> {
    let pi = random_policy(seed, NS, NA);
    let mut ev = Evaluator::new(
        Shape::new(NS, NA),
        EvalSettings {
            occupancy: mode,
            ..Default::default()
        },
    );
    let lin = Linear::new(vec![0.0; NS * NA]);
    ev.evaluate(mdp.gamma(), mdp.initial(), mdp.kernel(), &pi, &lin)
        .unwrap()
        .occupancy
        .clone()
}

fn utilities(mdp: &rrl::model::Mdp, mode: OccupancyMode) -> Vec<Arc<dyn Utility>> {
    let shape = Shape::new(NS, NA);
    let mut r = rng(99);
    let c: Vec<f64> = (0..shape.len()).map(|_| unif(&mut r)).collect();
    let c1: Vec<f64> = (0..shape.len()).map(|_| unif(&mut r)).collect();
    let lam_e = reference_occupancy(mdp, 7, mode);
    let lam_ref = reference_occupancy(mdp, 8, mode);
    let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
    let scale = mode.scale(GAMMA);
    // Thresholds far from the occupancies the tests visit: feasible for the barrier, violated
    // for the penalty (so that its max(0, ·) has no kink nearby).
    let barrier = Constrained::new(
        c.clone(),
        vec![(c1.clone(), dot(&c1, &lam_ref) + 2.0 * scale)],
        0.3,
        ConstraintForm::LogBarrier,
    );
    let penalty = Constrained::new(
        c.clone(),
        vec![(c1.clone(), 0.1 * scale)],
        0.7,
        ConstraintForm::QuadraticPenalty,
    );
    // Costs on the transitions of the model's pattern (SPEC §1).
    let tc = TransitionCostModel::new(
        mdp.kernel().pattern().clone(),
        (0..mdp.kernel().pattern().nnz())
            .map(|_| 2.0 * unif(&mut r) - 1.0)
            .collect(),
    );
    let on = |u: Box<dyn Utility>| OnTransitions::new(u, tc.clone());
    vec![
        Arc::new(on(Box::new(Linear::new(c.clone())))),
        Arc::new(on(Box::new(EntropyRegularized::new(c.clone(), 0.4)))),
        Arc::new(
            Sum::new(vec![
                (0.5, Box::new(StateEntropy) as Box<dyn Utility>),
                (1.5, Box::new(on(Box::new(Linear::new(c1.clone()))))),
            ])
            .unwrap(),
        ),
        Arc::new(Linear::new(c.clone())),
        Arc::new(StateEntropy),
        Arc::new(StateActionEntropy::new()),
        Arc::new(KlImitation::new(lam_e.clone())),
        Arc::new(Distance::new(lam_e.clone())),
        Arc::new(barrier),
        Arc::new(penalty),
        Arc::new(EntropyRegularized::new(c.clone(), 0.4)),
        Arc::new(
            Sum::new(vec![
                (0.5, Box::new(StateEntropy) as Box<dyn Utility>),
                (2.0, Box::new(Linear::new(c))),
            ])
            .unwrap(),
        ),
    ]
}

fn policies() -> Vec<(Arc<dyn PolicyParameterization>, Vec<f64>)> {
    let shape = Shape::new(NS, NA);
    let mut r = rng(5);
    let soft: Vec<f64> = (0..shape.len()).map(|_| 2.0 * unif(&mut r) - 1.0).collect();
    let dim = 4;
    let feats: Vec<f64> = (0..shape.len() * dim)
        .map(|_| 2.0 * unif(&mut r) - 1.0)
        .collect();
    let ll: Vec<f64> = (0..dim).map(|_| unif(&mut r) - 0.5).collect();
    vec![
        (Arc::new(Direct::new(shape, 0.0)), random_policy(3, NS, NA)),
        (Arc::new(Softmax::new(shape, 10.0)), soft),
        (Arc::new(LogLinear::new(shape, dim, feats, 10.0)), ll),
    ]
}

fn kernels(mdp: &rrl::model::Mdp) -> Vec<(Arc<dyn KernelParameterization>, Vec<f64>)> {
    let bases: Vec<Kernel> = (0..3)
        .map(|i| random_mdp(40 + i, NS, NA, GAMMA).kernel().clone())
        .collect();
    vec![
        (
            Arc::new(DirectKernel::new(mdp.kernel().pattern().clone())),
            mdp.kernel().values().to_vec(),
        ),
        (Arc::new(Mixture::new(&bases)), vec![0.5, 0.3, 0.2]),
    ]
}

fn central_difference(f: &mut dyn FnMut(&[f64]) -> f64, x: &[f64], h: f64) -> Vec<f64> {
    let mut y = x.to_vec();
    (0..x.len())
        .map(|i| {
            // Fourth-order central stencil: truncation O(h⁴), rounding O(ε/h).
            let mut at = |d: f64| {
                y[i] = x[i] + d;
                let v = f(&y);
                y[i] = x[i];
                v
            };
            (-at(2.0 * h) + 8.0 * at(h) - 8.0 * at(-h) + at(-2.0 * h)) / (12.0 * h)
        })
        .collect()
}

fn check_all(mode: OccupancyMode) {
    let mdp = random_mdp(1, NS, NA, GAMMA);
    let mut checked = 0;
    for u in utilities(&mdp, mode) {
        for (pol, theta) in policies() {
            for (ker, xi) in kernels(&mdp) {
                let prob = Problem::new(
                    &mdp,
                    u.clone(),
                    pol.clone(),
                    ker.clone(),
                    EvalSettings {
                        occupancy: mode,
                        ..Default::default()
                    },
                );
                let mut ws = prob.workspace();
                let mut gt = vec![0.0; pol.n_params()];
                let mut gx = vec![0.0; ker.n_params()];
                prob.gradients_into(&mut ws, &theta, &xi, &mut gt, &mut gx)
                    .unwrap();
                let h = 1e-4;
                let fd_t = central_difference(
                    &mut |t| prob.objective(&mut ws, t, &xi).unwrap(),
                    &theta,
                    h,
                );
                let fd_x = central_difference(
                    &mut |x| prob.objective(&mut ws, &theta, x).unwrap(),
                    &xi,
                    h,
                );
                let (et, ex) = (rel_err(&gt, &fd_t), rel_err(&gx, &fd_x));
                let tag = format!("{} × {} × {} ({mode:?})", u.name(), pol.name(), ker.name());
                assert!(et < 1e-6, "{tag}: policy gradient relative error {et:e}");
                assert!(ex < 1e-6, "{tag}: kernel gradient relative error {ex:e}");
                checked += 1;
            }
        }
    }
    assert_eq!(checked, 12 * 3 * 2);
}

#[test]
fn gradients_match_finite_differences_unnormalized() {
    check_all(OccupancyMode::Unnormalized);
}

#[test]
fn gradients_match_finite_differences_normalized() {
    check_all(OccupancyMode::Normalized);
}
