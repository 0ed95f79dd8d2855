//! Algorithm 2 and the double loop reach the robust DP optimum on linear problems, certify with
//! a closed gap, and solve the public two-state check.

mod common;

use std::sync::Arc;

use common::*;
use rrl::ambiguity::{build, Radius, Support};
use rrl::certify::{certify, KernelSource};
use rrl::eval::EvalSettings;
use rrl::model::json as model_json;
use rrl::model::Kernel;
use rrl::model::Mdp;
use rrl::policy::{Direct, PolicyParameterization};
use rrl::robust::{Nature, RobustMdp};
use rrl::solve::algorithm2::{
    Algorithm2, Algorithm2Settings, DoubleLoop, DoubleLoopSettings, GlobalResult,
};
use rrl::solve::robust_dp::{solve, DpSettings};
use rrl::solve::{run, Limits, Status};
use rrl::utility::{Linear, Shape, StateEntropy, Utility};

fn both(
    mdp: &Mdp,
    set: &str,
    radius: f64,
    support: Support,
    u: Arc<dyn Utility>,
) -> [GlobalResult; 2] {
    let s = build(set, mdp.kernel(), &Radius::Scalar(radius), support, 0.0).unwrap();
    let pol: Arc<dyn PolicyParameterization> = Arc::new(Direct::new(
        Shape::new(mdp.n_states(), mdp.n_actions()),
        0.0,
    ));
    let a2 = Algorithm2::new(
        mdp,
        s.as_ref(),
        &u,
        pol.clone(),
        Algorithm2Settings::default(),
    )
    .unwrap();
    let r2 = run(a2, &mut [], Limits::default()).unwrap();
    let dl = DoubleLoop::new(mdp, s.as_ref(), &u, pol, DoubleLoopSettings::default()).unwrap();
    let rd = run(dl, &mut [], Limits::default()).unwrap();
    [r2, rd]
}

fn dp_optimum(mdp: &Mdp, set: &str, radius: f64) -> f64 {
    let s = build(
        set,
        mdp.kernel(),
        &Radius::Scalar(radius),
        Support::Full,
        0.0,
    )
    .unwrap();
    let dp = solve(
        RobustMdp::new(mdp, s.as_ref(), Nature::Adversarial),
        DpSettings {
            tolerance: 1e-12,
            ..DpSettings::default()
        },
    )
    .unwrap();
    mdp.initial()
        .iter()
        .zip(&dp.values)
        .map(|(a, b)| a * b)
        .sum()
}

#[test]
fn linear_problems_reach_the_robust_optimum() {
    // (seed, set, whether the double loop is known to get there too)
    for (seed, set, dl_ok) in [
        (1, "s-rect-l1", true),
        (2, "sa-rect-l1", true),
        (3, "s-rect-l1", false),
        (4, "sa-rect-l1", false),
        (5, "sa-rect-l1", false),
    ] {
        let mdp = random_mdp(seed, 5, 3, 0.9);
        let s = build(set, mdp.kernel(), &Radius::Scalar(0.3), Support::Full, 0.0).unwrap();
        let opt = dp_optimum(&mdp, set, 0.3);
        let u: Arc<dyn Utility> = Arc::new(Linear::new(mdp.cost().to_vec()));
        let [a2, dl] = both(&mdp, set, 0.3, Support::Full, u.clone());
        for (name, r, must) in [("algorithm2", &a2, true), ("double-loop", &dl, dl_ok)] {
            let rel = (r.worst_case - opt) / opt.abs();
            eprintln!(
                "{set} seed {seed} {name}: {:?} after {} iterations, rel error {rel:.2e}",
                r.status, r.iterations
            );
            let c = certify(
                &mdp,
                s.as_ref(),
                u.as_ref(),
                &EvalSettings::default(),
                &r.policy,
                &held(s.pattern(), &r.candidates)
                    .iter()
                    .map(KernelSource::Held)
                    .collect::<Vec<_>>(),
            )
            .unwrap();
            // Valid bounds: the worst case never below the optimum, the lower bound never above.
            assert!(rel > -1e-12, "{set} {name}: Φ below the optimum");
            assert!(
                c.lower <= opt + 1e-9 * opt.abs(),
                "{set} {name}: lower {} vs {opt}",
                c.lower
            );
            if must || rel.abs() < 1e-6 {
                assert!(
                    rel.abs() < 1e-6,
                    "{set} seed {seed} {name}: Φ = {} vs DP {opt} ({:?})",
                    r.worst_case,
                    r.status
                );
                assert!(c.gap < 1e-6 * opt.abs(), "{set} {name}: gap {}", c.gap);
            } else {
                // The local method stops short at a kink of Φ: it never claims convergence
                // there, and the certificate shows the gap.
                assert_ne!(r.status, Status::Converged, "{set} seed {seed} {name}");
                assert!(c.gap > 1e-6 * opt.abs(), "{set} {name}: gap {}", c.gap);
            }
        }
    }
}

#[test]
fn two_state_check() {
    let text = r#"{"gamma":0.9,"initial":[1.0,0.0],"transitions":[[[0.9,0.1],[0.1,0.9]],[[0.1,0.9],[0.9,0.1]]],"cost":[[1.0,1.2],[0.0,0.2]]}"#;
    let mdp = model_json::parse(text, None).unwrap();
    let u: Arc<dyn Utility> = Arc::new(Linear::new(mdp.cost().to_vec()));
    for r in both(&mdp, "sa-rect-l1", 0.2, Support::Full, u) {
        assert!((r.worst_case - 3.36).abs() < 1e-9, "{}", r.worst_case);
        assert!(
            (r.policy[1] - 1.0).abs() < 1e-9 && (r.policy[2] - 1.0).abs() < 1e-9,
            "{:?}",
            r.policy
        );
    }
}

#[test]
fn convex_utility_improves_on_the_start() {
    let mdp = random_mdp(8, 5, 3, 0.9);
    let u: Arc<dyn Utility> = Arc::new(StateEntropy);
    for r in both(&mdp, "s-rect-l1", 0.2, Support::Full, u.clone()) {
        assert_ne!(r.status, Status::NumericalError);
        let s = build(
            "s-rect-l1",
            mdp.kernel(),
            &Radius::Scalar(0.2),
            Support::Full,
            0.0,
        )
        .unwrap();
        let c = certify(
            &mdp,
            s.as_ref(),
            u.as_ref(),
            &EvalSettings::default(),
            &r.policy,
            &held(s.pattern(), &r.candidates)
                .iter()
                .map(KernelSource::Held)
                .collect::<Vec<_>>(),
        )
        .unwrap();
        assert!(
            c.lower <= c.upper + 1e-9
                && (c.upper - r.worst_case).abs() < 1e-9 * r.worst_case.abs().max(1.0)
        );
        eprintln!("entropy: Φ = {}, lower {}, gap {}", c.upper, c.lower, c.gap);
    }
}

/// Algorithm 2 stops on its certified gap: on a linear problem where its schedules would creep
/// through all 5000 iterations (seed 3), it ends converged within a hundred, its gap at most
/// 1e-6 and its worst case within that of robust DP's optimum (an independent solver); with
/// `gap = 0` it runs its full `k` and reports no gap.
#[test]
fn algorithm2_stops_on_its_certified_gap() {
    let mdp = random_mdp(3, 5, 3, 0.9);
    let set = build(
        "s-rect-l1",
        mdp.kernel(),
        &Radius::Scalar(0.3),
        Support::Full,
        0.0,
    )
    .unwrap();
    let opt = dp_optimum(&mdp, "s-rect-l1", 0.3);
    let u: Arc<dyn Utility> = Arc::new(Linear::new(mdp.cost().to_vec()));
    let pol: Arc<dyn PolicyParameterization> = Arc::new(Direct::new(
        Shape::new(mdp.n_states(), mdp.n_actions()),
        0.0,
    ));
    let go = |s: Algorithm2Settings| {
        let a2 = Algorithm2::new(&mdp, set.as_ref(), &u, pol.clone(), s).unwrap();
        run(a2, &mut [], Limits::default()).unwrap()
    };
    let r = go(Algorithm2Settings::default());
    assert_eq!(r.status, Status::Converged);
    assert!(r.iterations <= 100, "{} iterations", r.iterations);
    let gap = r.gap.expect("a certified gap");
    assert!((0.0..=1e-6).contains(&gap), "gap {gap}");
    assert!(r.worst_case >= opt - 1e-12 && r.worst_case - opt <= 1e-6);
    let off = go(Algorithm2Settings {
        gap: 0.0,
        k: 200,
        ..Algorithm2Settings::default()
    });
    assert_eq!(
        (off.status, off.iterations, off.gap),
        (Status::Finished, 200, None)
    );
    let bad = Algorithm2::new(
        &mdp,
        set.as_ref(),
        &u,
        pol.clone(),
        Algorithm2Settings {
            gap_every: 0,
            ..Algorithm2Settings::default()
        },
    );
    assert!(bad.is_err(), "gap_every = 0 is refused");
}

/// Candidate kernels (on the set's pattern) as kernels to hand to `certify`.
fn held(pattern: &Arc<rrl::model::Pattern>, candidates: &[Vec<f64>]) -> Vec<Kernel> {
    candidates
        .iter()
        .map(|c| Kernel::new(pattern.clone(), c.clone()))
        .collect()
}
