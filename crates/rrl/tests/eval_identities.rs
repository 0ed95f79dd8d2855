//! Closed-form identities of exact evaluation, the CRAAM 3-state chain (SPEC §10), and the
//! agreement of the three linear solvers.

mod common;

use common::*;
use rrl::eval::{
    EvalError, EvalSettings, Evaluator, LinearError, LinearSettings, LinearSolver, OccupancyMode,
};
use rrl::model::{MdpBuilder, Sense};
use rrl::utility::{Linear, Shape, StateEntropy};

fn settings(solver: LinearSolver, occupancy: OccupancyMode) -> EvalSettings {
    EvalSettings {
        occupancy,
        linear: LinearSettings {
            solver,
            ..Default::default()
        },
    }
}

#[test]
fn occupancy_mass_and_value_identity() {
    for (seed, gamma) in [(1, 0.5), (2, 0.9), (3, 0.99)] {
        let mdp = random_mdp(seed, 6, 3, gamma);
        let pi = random_policy(seed + 10, 6, 3);
        let lin = Linear::new(mdp.cost().to_vec());
        let mut ev = Evaluator::new(Shape::new(6, 3), EvalSettings::default());
        let e = ev
            .evaluate(gamma, mdp.initial(), mdp.kernel(), &pi, &lin)
            .unwrap()
            .clone();
        let mass: f64 = e.occupancy.iter().sum();
        assert!(
            (mass - 1.0 / (1.0 - gamma)).abs() < 1e-10 / (1.0 - gamma),
            "mass {mass}"
        );
        // ⟨c, λ⟩ = ρᵀ V^c
        let rho_v: f64 = mdp.initial().iter().zip(&e.v).map(|(a, b)| a * b).sum();
        assert!((e.objective - rho_v).abs() < 1e-10 * rho_v.abs().max(1.0));
        // normalized = (1 − γ) × unnormalized
        let mut evn = Evaluator::new(
            Shape::new(6, 3),
            settings(LinearSolver::Auto, OccupancyMode::Normalized),
        );
        let en = evn
            .evaluate(gamma, mdp.initial(), mdp.kernel(), &pi, &lin)
            .unwrap();
        for (a, b) in en.occupancy.iter().zip(&e.occupancy) {
            assert!((a - (1.0 - gamma) * b).abs() < 1e-12);
        }
        assert!((en.occupancy.iter().sum::<f64>() - 1.0).abs() < 1e-12);
    }
}

#[test]
fn craam_three_state_chain() {
    let mut b = MdpBuilder::new(3, 2, Sense::Reward).gamma(0.9);
    for (s, a, t, p, r) in [
        (0, 1, 1, 1.0, 0.0),
        (1, 1, 2, 1.0, 0.0),
        (2, 1, 2, 1.0, 1.1),
        (0, 0, 0, 1.0, 0.0),
        (1, 0, 0, 1.0, 1.0),
        (2, 0, 1, 1.0, 1.0),
    ] {
        b.add_transition_with_cost(s, a, t, p, r);
    }
    let mdp = b.build().unwrap();
    let pi = vec![0.0, 1.0, 0.0, 1.0, 0.0, 1.0];
    let lin = Linear::new(mdp.cost().to_vec());
    for solver in [
        LinearSolver::DenseLu,
        LinearSolver::SparseLu,
        LinearSolver::Krylov,
    ] {
        let mut ev = Evaluator::new(
            Shape::new(3, 2),
            settings(solver, OccupancyMode::Unnormalized),
        );
        let e = ev
            .evaluate(0.9, mdp.initial(), mdp.kernel(), &pi, &lin)
            .unwrap();
        let v: Vec<f64> = e.v.iter().map(|&x| mdp.to_model_sense(x)).collect();
        for (got, want) in v.iter().zip([8.91, 9.9, 11.0]) {
            assert!((got - want).abs() < 1e-10, "{solver:?}: V = {v:?}");
        }
        for (got, want) in e
            .state_occupancy
            .iter()
            .zip([1.0 / 3.0, 0.633333333333, 9.033333333333])
        {
            assert!(
                (got - want).abs() < 1e-9,
                "{solver:?}: d = {:?}",
                e.state_occupancy
            );
        }
    }
}

#[test]
fn three_solvers_agree_on_a_sparse_garnet() {
    let mdp = rrl::model::generators::garnet(300, 4, 5, 0.95, 7);
    let pi = random_policy(4, 300, 4);
    let mut outs = Vec::new();
    for solver in [
        LinearSolver::DenseLu,
        LinearSolver::SparseLu,
        LinearSolver::Krylov,
    ] {
        let mut ev = Evaluator::new(
            Shape::new(300, 4),
            settings(solver, OccupancyMode::Unnormalized),
        );
        let e = ev
            .evaluate(0.95, mdp.initial(), mdp.kernel(), &pi, &StateEntropy)
            .unwrap();
        assert!(
            e.report.residual_occupancy < 1e-11 && e.report.residual_value < 1e-11,
            "{solver:?}: {:?}",
            e.report
        );
        outs.push((e.occupancy.clone(), e.q.clone()));
        // The occupancy alone (one transposed solve, no weights for A) is the same, bit for
        // bit, from a fresh evaluator and from this one.
        let alone = Evaluator::new(
            Shape::new(300, 4),
            settings(solver, OccupancyMode::Unnormalized),
        )
        .occupancy(0.95, mdp.initial(), mdp.kernel(), &pi)
        .unwrap();
        assert_eq!(alone, outs.last().unwrap().0, "{solver:?}");
        let again = ev
            .occupancy(0.95, mdp.initial(), mdp.kernel(), &pi)
            .unwrap();
        assert_eq!(again, alone, "{solver:?}");
    }
    for o in &outs[1..] {
        assert!(rel_err(&o.0, &outs[0].0) < 1e-10);
        assert!(rel_err(&o.1, &outs[0].1) < 1e-10);
    }
}

#[test]
fn gmres_that_cannot_converge_returns_an_error() {
    let mdp = rrl::model::generators::garnet(200, 3, 5, 0.99, 3);
    let pi = random_policy(5, 200, 3);
    let s = EvalSettings {
        occupancy: OccupancyMode::Unnormalized,
        linear: LinearSettings {
            solver: LinearSolver::Krylov,
            max_iterations: 2,
            restart: 2,
            ..Default::default()
        },
    };
    let mut ev = Evaluator::new(Shape::new(200, 3), s);
    let err = ev
        .evaluate(0.99, mdp.initial(), mdp.kernel(), &pi, &StateEntropy)
        .unwrap_err();
    match &err {
        EvalError::Linear(LinearError::NotConverged {
            method, residual, ..
        }) => {
            assert_eq!(*method, "gmres");
            assert!(*residual > 1e-12);
        }
        other => panic!("unexpected {other:?}"),
    }
    assert!(err.to_string().contains("did not converge"), "{err}");
}

/// A deterministic 300-cycle: P_π is a permutation, so GMRES needs ~300 iterations and auto
/// factors instead. With `listed` every next state is in the pattern (probability 0 off the
/// cycle, as a CRAAM file may list them): the dense path; else the sparse one. Closed forms
/// with ρ = e₀ and c(s) = s mod 7: V(s) = Σ_{t<n} γ^t c(s+t) / (1 − γⁿ), d(s) = γ^s / (1 − γⁿ).
fn cycle_falls_back(listed: bool, method: &str) {
    let (n, g) = (300usize, 0.999f64);
    let mut b = rrl::model::MdpBuilder::new(n, 1, Sense::Cost);
    for s in 0..n {
        for t in 0..n {
            if t == (s + 1) % n {
                b.add_transition(s, 0, t, 1.0);
            } else if listed {
                b.add_transition(s, 0, t, 0.0);
            }
        }
        b.set_cost(s, 0, (s % 7) as f64);
    }
    let mut rho = vec![0.0; n];
    rho[0] = 1.0;
    let mdp = b.gamma(g).initial(rho).build().unwrap();
    let c: Vec<f64> = (0..n).map(|s| (s % 7) as f64).collect();
    let lin = Linear::new(mdp.cost().to_vec());
    let mut ev = Evaluator::new(Shape::new(n, 1), EvalSettings::default());
    let e = ev
        .evaluate(g, mdp.initial(), mdp.kernel(), &vec![1.0; n], &lin)
        .unwrap();
    assert_eq!(e.report.method, method);
    let gn = g.powi(n as i32);
    for s in 0..n {
        let v: f64 = (0..n)
            .map(|t| g.powi(t as i32) * c[(s + t) % n])
            .sum::<f64>()
            / (1.0 - gn);
        assert!(
            (e.v[s] - v).abs() < 1e-8 * v.max(1.0),
            "V({s}) = {} vs {v}",
            e.v[s]
        );
        let d = g.powi(s as i32) / (1.0 - gn);
        assert!((e.state_occupancy[s] - d).abs() < 1e-9 * d, "d({s})");
    }
}

#[test]
fn auto_falls_back_to_lu_when_dense_gmres_stalls() {
    cycle_falls_back(true, "dense-lu");
}

#[test]
fn auto_falls_back_to_sparse_lu_when_sparse_gmres_stalls() {
    cycle_falls_back(false, "sparse-lu");
}

/// A linearization (the occupancy solve alone) gives `evaluate`'s `f`, `λ`, `r = ∇f` and
/// expected costs on transitions bit for bit, and no values; the evaluation after it is whole
/// again. State entropy on a Garnet; a linear cost with costs on transitions on a CRAAM model.
#[test]
fn a_linearization_is_the_evaluation_without_its_values() {
    use rrl::utility::{OnTransitions, Utility};
    use std::sync::Arc;
    let text = "idstatefrom,idaction,idstateto,probability,reward\n\
                0,0,0,0.3,1\n0,0,1,0.7,2\n0,1,2,0.5,0\n0,1,1,0.5,3\n\
                1,0,2,0.6,1\n1,0,0,0.4,-1\n1,1,1,1.0,0.5\n\
                2,0,0,0.2,2\n2,0,1,0.3,1\n2,0,2,0.5,0\n2,1,0,1.0,1\n";
    let craam = rrl::model::craam::parse(text, 0.9).unwrap();
    let tc = craam
        .transition_cost()
        .expect("costs on transitions")
        .clone();
    let cases: Vec<(rrl::model::Mdp, Arc<dyn Utility>)> = vec![
        (
            rrl::model::generators::garnet(300, 3, 5, 0.95, 4),
            Arc::new(StateEntropy),
        ),
        (
            craam.clone(),
            Arc::new(OnTransitions::new(
                Box::new(Linear::new(craam.cost().to_vec())),
                tc,
            )),
        ),
    ];
    for (mdp, u) in &cases {
        let shape = Shape::new(mdp.n_states(), mdp.n_actions());
        let pi = random_policy(8, mdp.n_states(), mdp.n_actions());
        let mut ev = Evaluator::new(shape, EvalSettings::default());
        let full = ev
            .evaluate(mdp.gamma(), mdp.initial(), mdp.kernel(), &pi, u.as_ref())
            .unwrap()
            .clone();
        let mut other = Evaluator::new(shape, EvalSettings::default());
        let lin = other
            .linearize(mdp.gamma(), mdp.initial(), mdp.kernel(), &pi, u.as_ref())
            .unwrap()
            .clone();
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let name = u.name();
        assert_eq!(full.objective.to_bits(), lin.objective.to_bits(), "{name}");
        assert_eq!(bits(&full.occupancy), bits(&lin.occupancy), "{name}");
        assert_eq!(bits(&full.pseudo_cost), bits(&lin.pseudo_cost), "{name}");
        assert_eq!(
            bits(&full.expected_cost),
            bits(&lin.expected_cost),
            "{name}"
        );
        assert!(lin.v.is_empty() && lin.q.is_empty(), "{name}");
        if u.transition_cost().is_some() {
            assert_eq!(lin.expected_cost.len(), shape.len(), "{name}");
        }
        assert!(full.v.len() == mdp.n_states() && full.q.len() == shape.len());
        let again = other
            .evaluate(mdp.gamma(), mdp.initial(), mdp.kernel(), &pi, u.as_ref())
            .unwrap();
        assert_eq!(bits(&again.v), bits(&full.v), "{name}");
        assert_eq!(bits(&again.q), bits(&full.q), "{name}");
    }
}
