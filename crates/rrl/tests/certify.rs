//! Lower bounds and certificates: the conic programs against Frank-Wolfe and against the
//! policies they recover, the public two-state check, certificates of exact robust DP, and the
//! monotonicity of successive linearization.

#![allow(clippy::needless_range_loop)]

mod common;

use std::sync::Arc;

use common::*;
use rrl::ambiguity::{build, Radius, Support};
use rrl::certify::{certify, certify_evaluated, frank_wolfe, lower_bound, Evaluated, KernelSource};
use rrl::eval::{EvalSettings, Evaluator, OccupancyMode};
use rrl::model::json as model_json;
use rrl::model::Mdp;
use rrl::robust::{
    robust_evaluate, BellmanWorkspace, LinearEval, Nature, RobustEvalSettings, RobustMdp,
};
use rrl::solve::robust_dp::{solve, DpSettings};
use rrl::utility::*;

fn utilities(mdp: &Mdp) -> Vec<(&'static str, Arc<dyn Utility>)> {
    let (ns, na) = (mdp.n_states(), mdp.n_actions());
    let shape = Shape::new(ns, na);
    let mut ev = Evaluator::new(shape, EvalSettings::default());
    let expert_pi = random_policy(77, ns, na);
    let expert = ev
        .evaluate(
            mdp.gamma(),
            mdp.initial(),
            mdp.kernel(),
            &expert_pi,
            &Linear::new(vec![0.0; ns * na]),
        )
        .unwrap()
        .occupancy
        .clone();
    let c = mdp.cost().to_vec();
    let c1: Vec<f64> = (0..ns * na).map(|k| ((k * 7) % 5) as f64 / 5.0).collect();
    vec![
        ("linear", Arc::new(Linear::new(c.clone()))),
        ("state-entropy", Arc::new(StateEntropy)),
        ("state-action-entropy", Arc::new(StateActionEntropy::new())),
        ("kl-imitation", Arc::new(KlImitation::new(expert.clone()))),
        ("distance", Arc::new(Distance::new(expert))),
        (
            "entropy-regularized",
            Arc::new(EntropyRegularized::new(c.clone(), 0.3)),
        ),
        (
            "barrier",
            Arc::new(Constrained::new(
                c.clone(),
                vec![(c1.clone(), 6.0)],
                0.5,
                ConstraintForm::LogBarrier,
            )),
        ),
        (
            "penalty",
            Arc::new(Constrained::new(
                c,
                vec![(c1, 3.0)],
                2.0,
                ConstraintForm::QuadraticPenalty,
            )),
        ),
    ]
}

#[test]
fn conic_bounds_match_their_policies_and_frank_wolfe() {
    let mdp = random_mdp(21, 5, 3, 0.9);
    let shape = Shape::new(5, 3);
    for mode in [OccupancyMode::Unnormalized, OccupancyMode::Normalized] {
        let eval = EvalSettings {
            occupancy: mode,
            ..EvalSettings::default()
        };
        for (name, u) in utilities(&mdp) {
            if name == "barrier" && mode == OccupancyMode::Normalized {
                continue; // the threshold is set for unnormalized occupancies
            }
            let lb = lower_bound(&mdp, mdp.kernel(), u.as_ref(), &eval).unwrap();
            // The bound is attained (to solver accuracy) by the recovered policy...
            assert!(
                (lb.primal - lb.value).abs() <= 1e-6 * lb.value.abs().max(1.0),
                "{name} {mode:?}: {} vs {}",
                lb.primal,
                lb.value
            );
            // ...and no random policy beats it.
            let mut ev = Evaluator::new(shape, eval.clone());
            for seed in 0..20 {
                let pi = random_policy(seed, 5, 3);
                let f = ev
                    .evaluate(mdp.gamma(), mdp.initial(), mdp.kernel(), &pi, u.as_ref())
                    .unwrap()
                    .objective;
                assert!(
                    f >= lb.value - 1e-9 * f.abs().max(1.0),
                    "{name}: random policy {f} below the bound {}",
                    lb.value
                );
            }
            // Frank-Wolfe brackets the same minimum from both sides.
            if name != "barrier" {
                let fw = frank_wolfe(&mdp, mdp.kernel(), u.as_ref(), &eval, 1e-7, 20_000).unwrap();
                assert!(
                    fw.value <= lb.primal + 1e-7 * lb.primal.abs().max(1.0),
                    "{name}: FW bound {} above the optimum {}",
                    fw.value,
                    lb.primal
                );
                assert!(
                    fw.primal >= lb.value - 1e-7 * lb.value.abs().max(1.0),
                    "{name}: FW point {} below the bound {}",
                    fw.primal,
                    lb.value
                );
                assert!(
                    (fw.primal - lb.primal).abs() < 1e-3 * lb.primal.abs().max(1.0),
                    "{name}: FW {} vs conic {}",
                    fw.primal,
                    lb.primal
                );
            }
        }
    }
}

#[test]
fn radius_zero_certificates_close() {
    let mdp = random_mdp(22, 4, 3, 0.9);
    let eval = EvalSettings::default();
    let set = build(
        "s-rect-l1",
        mdp.kernel(),
        &Radius::Scalar(0.0),
        Support::Full,
        0.0,
    )
    .unwrap();
    for (name, u) in utilities(&mdp) {
        let lb = lower_bound(&mdp, mdp.kernel(), u.as_ref(), &eval).unwrap();
        let c = certify(&mdp, set.as_ref(), u.as_ref(), &eval, &lb.policy, &[]).unwrap();
        assert!(
            c.gap.abs() <= 1e-6 * c.upper.abs().max(1.0),
            "{name}: upper {} lower {}",
            c.upper,
            c.lower
        );
        assert!(
            (c.lower - lb.value).abs() <= 1e-6 * lb.value.abs().max(1.0),
            "{name}"
        );
        // An extra kernel equal to the worst one keeps that kernel's bound (not bounded
        // again): the same value as bounding it afresh, and the same certificate.
        let worst = c.worst_kernel.clone();
        let again = certify(
            &mdp,
            set.as_ref(),
            u.as_ref(),
            &eval,
            &lb.policy,
            &[KernelSource::Held(&worst)],
        )
        .unwrap();
        let (label, value) = again.bounds.last().unwrap();
        // (At radius 0 the worst kernel is the nominal one, bounded first.)
        assert!(label.starts_with("extra-0: as nominal"), "{label}");
        let fresh = lower_bound(&mdp, &c.worst_kernel, u.as_ref(), &eval).unwrap();
        assert_eq!(*value, fresh.value, "{name}");
        assert_eq!((again.lower, again.upper), (c.lower, c.upper), "{name}");
    }
}

#[test]
fn public_two_state_check() {
    let text = r#"{"gamma":0.9,"initial":[1.0,0.0],"transitions":[[[0.9,0.1],[0.1,0.9]],[[0.1,0.9],[0.9,0.1]]],"cost":[[1.0,1.2],[0.0,0.2]]}"#;
    let mdp = model_json::parse(text, None).unwrap();
    let set = build(
        "sa-rect-l1",
        mdp.kernel(),
        &Radius::Scalar(0.2),
        Support::Full,
        0.0,
    )
    .unwrap();
    let r = solve(
        RobustMdp::new(&mdp, set.as_ref(), Nature::Adversarial),
        DpSettings {
            tolerance: 1e-12,
            ..DpSettings::default()
        },
    )
    .unwrap();
    assert!(
        (r.values[0] - 3.36).abs() < 1e-10 && (r.values[1] - 2.16).abs() < 1e-10,
        "{:?}",
        r.values
    );
    assert_eq!(r.policy, vec![0.0, 1.0, 1.0, 0.0]);
    let u = Linear::new(mdp.cost().to_vec());
    let c = certify(
        &mdp,
        set.as_ref(),
        &u,
        &EvalSettings::default(),
        &r.policy,
        &[],
    )
    .unwrap();
    assert!((c.upper - 3.36).abs() < 1e-9, "upper {}", c.upper);
    assert!((c.lower - 3.36).abs() < 1e-6, "lower {}", c.lower);
    assert!(c.gap < 1e-6);
}

#[test]
fn robust_dp_solutions_certify_with_zero_gap() {
    for (seed, name) in [
        (1, "s-rect-l1"),
        (2, "sa-rect-l1"),
        (3, "s-rect-l1"),
        (4, "sa-rect-linf"),
        (5, "s-rect-linf"),
    ] {
        let mdp = random_mdp(seed, 6, 3, 0.9);
        let set = build(name, mdp.kernel(), &Radius::Scalar(0.3), Support::Full, 0.0).unwrap();
        let r = solve(
            RobustMdp::new(&mdp, set.as_ref(), Nature::Adversarial),
            DpSettings {
                tolerance: 1e-11,
                ..DpSettings::default()
            },
        )
        .unwrap();
        let u = Linear::new(mdp.cost().to_vec());
        let c = certify(
            &mdp,
            set.as_ref(),
            &u,
            &EvalSettings::default(),
            &r.policy,
            &[],
        )
        .unwrap();
        let rho_v: f64 = mdp
            .initial()
            .iter()
            .zip(&r.values)
            .map(|(a, b)| a * b)
            .sum();
        assert!(
            (c.upper - rho_v).abs() < 1e-8,
            "{name}: upper {} vs DP {rho_v}",
            c.upper
        );
        assert!(
            c.gap < 1e-6 * c.upper.abs(),
            "{name}: gap {} (bounds {:?})",
            c.gap,
            c.bounds
        );
    }
}

#[test]
fn successive_linearization_never_decreases() {
    let mut checked = 0;
    for seed in 0..4u64 {
        let mdp = random_mdp(30 + seed, 5, 3, 0.9);
        let pi = random_policy(40 + seed, 5, 3);
        for (name, u) in utilities(&mdp) {
            if name == "linear" || name == "barrier" {
                continue;
            }
            for set_name in ["s-rect-l1", "sa-rect-linf", "s-rect-l2", "sa-rect-kl"] {
                let set = build(
                    set_name,
                    mdp.kernel(),
                    &Radius::Scalar(0.2),
                    Support::Full,
                    0.0,
                )
                .unwrap();
                let ev = robust_evaluate(
                    &mdp,
                    set.as_ref(),
                    u.as_ref(),
                    &pi,
                    &RobustEvalSettings::default(),
                )
                .unwrap();
                for w in ev.trace.windows(2) {
                    assert!(w[1] >= w[0], "{name} {set_name}: {:?}", ev.trace);
                }
                // The worst case is at least the nominal value.
                let mut e = Evaluator::new(Shape::new(5, 3), EvalSettings::default());
                let f0 = e
                    .evaluate(mdp.gamma(), mdp.initial(), mdp.kernel(), &pi, u.as_ref())
                    .unwrap()
                    .objective;
                assert!(ev.value >= f0 - 1e-12);
                assert!(set.contains(ev.kernel.values(), 1e-9));
                // The value is the utility at the kernel it reports (a kernel let go while the
                // oracle ran comes back as the one that was evaluated).
                let at_kernel = e
                    .evaluate(mdp.gamma(), mdp.initial(), &ev.kernel, &pi, u.as_ref())
                    .unwrap()
                    .objective;
                assert_eq!(
                    ev.value.to_bits(),
                    at_kernel.to_bits(),
                    "{name} {set_name}: {} at its kernel, {} reported",
                    at_kernel,
                    ev.value
                );
                checked += 1;
            }
        }
    }
    assert_eq!(checked, 4 * 6 * 4);
}

/// A certificate from a known robust evaluation equals [`certify`]'s, which evaluates again:
/// bit for bit for convex utilities (the same successive linearization), and for a linear
/// utility (robust values and worst kernel from robust policy evaluation) to rounding, with the
/// upper bound equal to `ρᵀv` of the robust values.
#[test]
fn certifying_a_known_evaluation_agrees_with_certify() {
    let mut checked = 0;
    for seed in 0..3u64 {
        let mdp = random_mdp(60 + seed, 5, 3, 0.9);
        let pi = random_policy(70 + seed, 5, 3);
        let eval = EvalSettings::default();
        for set_name in ["s-rect-l1", "sa-rect-l1", "s-rect-l2", "none"] {
            let set = build(
                set_name,
                mdp.kernel(),
                &Radius::Scalar(0.2),
                Support::Full,
                0.0,
            )
            .unwrap();
            for (name, u) in utilities(&mdp) {
                let again = certify(&mdp, set.as_ref(), u.as_ref(), &eval, &pi, &[]).unwrap();
                let what = format!("{name} {set_name} seed {seed}");
                if name == "linear" {
                    let rm = RobustMdp::new(&mdp, set.as_ref(), Nature::Adversarial);
                    let pv = rm
                        .policy_values(
                            &pi,
                            1e-14,
                            1000,
                            &mut BellmanWorkspace::default(),
                            &mut LinearEval::default(),
                        )
                        .unwrap();
                    let known = |responds_to| Evaluated {
                        kernel: pv.kernel.clone(),
                        values: Some(&pv.values),
                        responds_to,
                    };
                    let c = certify_evaluated(
                        &mdp,
                        set.as_ref(),
                        u.as_ref(),
                        &eval,
                        &pi,
                        known(None),
                        &[],
                    )
                    .unwrap();
                    // Letting the worst kernel go and building it again changes no bit.
                    let lean = certify_evaluated(
                        &mdp,
                        set.as_ref(),
                        u.as_ref(),
                        &eval,
                        &pi,
                        known(Some(&pv.responds_to)),
                        &[],
                    )
                    .unwrap();
                    let bits = |x: &[f64]| x.iter().map(|a| a.to_bits()).collect::<Vec<_>>();
                    assert_eq!(
                        [c.upper, c.lower, c.gap].map(f64::to_bits),
                        [lean.upper, lean.lower, lean.gap].map(f64::to_bits),
                        "{what}"
                    );
                    assert_eq!(c.bounds, lean.bounds, "{what}");
                    assert_eq!(bits(&c.bound_policy), bits(&lean.bound_policy), "{what}");
                    for (k, l) in [
                        (&c.worst_kernel, &lean.worst_kernel),
                        (&c.bound_kernel, &lean.bound_kernel),
                    ] {
                        assert_eq!(bits(k.values()), bits(l.values()), "{what}");
                    }
                    assert_eq!(bits(pv.kernel.values()), bits(lean.worst_kernel.values()));
                    let rho_v: f64 = mdp
                        .initial()
                        .iter()
                        .zip(&pv.values)
                        .map(|(a, b)| a * b)
                        .sum();
                    assert!(
                        (c.upper - rho_v).abs() < 1e-9,
                        "{what}: {} vs {rho_v}",
                        c.upper
                    );
                    assert!((c.upper - again.upper).abs() < 1e-9, "{what}");
                    assert!((c.lower - again.lower).abs() < 1e-9, "{what}");
                    assert!(c.trouble.is_none(), "{what}: {:?}", c.trouble);
                } else {
                    let ev = robust_evaluate(
                        &mdp,
                        set.as_ref(),
                        u.as_ref(),
                        &pi,
                        &RobustEvalSettings {
                            eval: eval.clone(),
                            ..RobustEvalSettings::default()
                        },
                    )
                    .unwrap();
                    let known = Evaluated {
                        kernel: ev.kernel.clone(),
                        values: None,
                        responds_to: None,
                    };
                    let c =
                        certify_evaluated(&mdp, set.as_ref(), u.as_ref(), &eval, &pi, known, &[])
                            .unwrap();
                    assert_eq!(c.upper.to_bits(), again.upper.to_bits(), "{what}");
                    assert_eq!(c.lower.to_bits(), again.lower.to_bits(), "{what}");
                    assert_eq!(c.trouble, again.trouble, "{what}");
                }
                checked += 1;
            }
        }
    }
    assert!(checked >= 24);
}

/// A kernel that an oracle gave is built again from its response, bit for bit: robust
/// evaluation's kernel from [`rrl::robust::Response`] (every set, with costs on transitions
/// too), and so [`certify`], which lets the worst kernel go and builds it again, reports robust
/// evaluation's kernel; an extra kernel that is built when needed gives the certificate of the
/// same kernel held.
#[test]
fn kernels_let_go_come_back_with_the_same_bits() {
    let bits = |x: &[f64]| x.iter().map(|a| a.to_bits()).collect::<Vec<_>>();
    let text = "idstatefrom,idaction,idstateto,probability,reward\n\
                0,0,0,0.3,1\n0,0,1,0.7,2\n0,1,2,0.5,0\n0,1,1,0.5,3\n\
                1,0,2,0.6,1\n1,0,0,0.4,-1\n1,1,1,1.0,0.5\n\
                2,0,0,0.2,2\n2,0,1,0.3,1\n2,0,2,0.5,0\n2,1,0,1.0,1\n";
    let models = [
        random_mdp(81, 6, 3, 0.9),
        rrl::model::craam::parse(text, 0.9).unwrap(),
    ];
    let eval = EvalSettings::default();
    let mut checked = 0;
    for mdp in &models {
        let (ns, na) = (mdp.n_states(), mdp.n_actions());
        let pi = random_policy(82, ns, na);
        for set_name in rrl::ambiguity::SET_NAMES {
            let set = build(
                set_name,
                mdp.kernel(),
                &Radius::Scalar(0.3),
                Support::Nominal,
                0.0,
            )
            .unwrap();
            let utilities: Vec<(&str, Arc<dyn Utility>)> = match mdp.transition_cost() {
                Some(tc) => vec![(
                    "linear",
                    Arc::new(OnTransitions::new(
                        Box::new(Linear::new(mdp.cost().to_vec())),
                        tc.clone(),
                    )),
                )],
                None => utilities(mdp),
            };
            for (name, u) in &utilities {
                let what = format!("{name} {set_name} ({ns} states)");
                let ev = robust_evaluate(
                    mdp,
                    set.as_ref(),
                    u.as_ref(),
                    &pi,
                    &RobustEvalSettings {
                        eval: eval.clone(),
                        ..RobustEvalSettings::default()
                    },
                )
                .unwrap();
                if let Some(r) = &ev.response {
                    let again = r.kernel(mdp, set.as_ref(), u.transition_cost(), &pi);
                    assert_eq!(bits(again.values()), bits(ev.kernel.values()), "{what}");
                }
                if *name == "linear" && set_name != "none" {
                    assert!(ev.response.is_some(), "{what}: an oracle's kernel");
                }
                let c = certify(mdp, set.as_ref(), u.as_ref(), &eval, &pi, &[]).unwrap();
                assert_eq!(
                    bits(c.worst_kernel.values()),
                    bits(ev.kernel.values()),
                    "{what}"
                );
                assert_eq!(c.upper.to_bits(), ev.value.to_bits(), "{what}");
                // An extra kernel held, and the same kernel built when needed.
                let other = c.bound_kernel.clone();
                let build = || other.clone();
                let held = certify(
                    mdp,
                    set.as_ref(),
                    u.as_ref(),
                    &eval,
                    &pi,
                    &[KernelSource::Held(&other)],
                )
                .unwrap();
                let built = certify(
                    mdp,
                    set.as_ref(),
                    u.as_ref(),
                    &eval,
                    &pi,
                    &[KernelSource::Built(&build)],
                )
                .unwrap();
                assert_eq!(
                    [held.upper, held.lower, held.gap].map(f64::to_bits),
                    [built.upper, built.lower, built.gap].map(f64::to_bits),
                    "{what}"
                );
                assert_eq!(held.bounds, built.bounds, "{what}");
                assert_eq!(
                    bits(held.bound_kernel.values()),
                    bits(built.bound_kernel.values()),
                    "{what}"
                );
                checked += 1;
            }
        }
    }
    assert!(checked >= 2 * 8, "{checked}");
}
