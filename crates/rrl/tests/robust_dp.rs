//! Robust dynamic programming: CRAAM's published numbers (SPEC §10), radius 0 against an
//! independent brute force over deterministic policies, s- vs sa-rectangular sets where they
//! coincide, monotonicity in the radius, and agreement of every method.

#![allow(clippy::needless_range_loop)]

mod common;

use common::*;
use rrl::ambiguity::{build, KernelRows, Objective, OracleScratch, Radius, Support, SET_NAMES};
use rrl::model::craam;
use rrl::model::{Mdp, MdpBuilder, Sense};
use rrl::robust::{Nature, RobustMdp};
use rrl::solve::robust_dp::{solve, DpMethod, DpResult, DpSettings};
use rrl::solve::Status;

#[test]
fn craam_l1_oracle() {
    // z = [1,2,5,4] under q̄ = [0.4,0.3,0.1,0.2]: nature minimizes the reward.
    let mut b = MdpBuilder::new(4, 1, Sense::Reward);
    for (t, p) in [0.4, 0.3, 0.1, 0.2].into_iter().enumerate() {
        b.add_transition(0, 0, t, p);
    }
    for s in 1..4 {
        b.add_transition(s, 0, s, 1.0);
    }
    let mdp = b.gamma(0.9).build().unwrap();
    let cost_v = [-1.0, -2.0, -5.0, -4.0]; // internal cost sense: v = −z
    for (t, expect) in [(0.0, 2.3), (1.0, 1.1), (2.0, 1.0)] {
        for name in ["sa-rect-l1", "s-rect-l1"] {
            let set = build(
                name,
                mdp.kernel(),
                &Radius::Scalar(t),
                Support::Nominal,
                0.0,
            )
            .unwrap();
            let mut xi = set.nominal().values().to_vec();
            let worst = -set.row_worst(
                0,
                0,
                Objective::new(&cost_v),
                &mut KernelRows::whole(&mut xi),
                &mut OracleScratch::default(),
            );
            assert!(
                (worst - expect).abs() < 1e-12,
                "{name} t={t}: {worst} vs {expect}"
            );
        }
    }
}

fn chain() -> Mdp {
    let text = "idstatefrom,idaction,idstateto,probability,reward\n\
                0,1,1,1,0\n1,1,2,1,0\n2,1,2,1,1.1\n0,0,0,1,0\n1,0,0,1,1.0\n2,0,1,1,1.0\n";
    craam::parse(text, 0.9).unwrap()
}

#[test]
fn craam_chain_every_method() {
    let mdp = chain();
    for set in SET_NAMES {
        for m in METHODS {
            let r = run(&mdp, set, 0.0, Support::Nominal, Nature::Adversarial, m);
            for (got, want) in r.values.iter().zip([8.91, 9.9, 11.0]) {
                assert!((got - want).abs() < 1e-8, "{set} {m:?}: {:?}", r.values);
            }
            for s in 0..3 {
                assert!(
                    (r.policy[s * 2 + 1] - 1.0).abs() < 1e-12,
                    "{set} {m:?}: policy {:?}",
                    r.policy
                );
            }
        }
    }
}

fn lottery() -> Mdp {
    let mut b = MdpBuilder::new(5, 2, Sense::Reward);
    b.add_transition(0, 0, 1, 0.5);
    b.add_transition(0, 0, 2, 0.5);
    b.add_transition(0, 1, 3, 0.5);
    b.add_transition(0, 1, 4, 0.5);
    for (s, r) in [(1, 2.0), (2, 3.0), (3, 1.0), (4, 4.0)] {
        for a in 0..2 {
            b.add_transition_with_cost(s, a, s, 1.0, r);
        }
    }
    b.gamma(0.9).build().unwrap()
}

#[test]
fn craam_lottery_robust_and_optimistic() {
    let mdp = lottery();
    for (t, robust, optimistic) in [(1.0, 18.0, 36.0), (0.5, 20.25, 29.25), (0.0, 22.5, 22.5)] {
        for m in METHODS {
            let r = run(
                &mdp,
                "sa-rect-l1",
                t,
                Support::Nominal,
                Nature::Adversarial,
                m,
            );
            assert!(
                (r.values[0] - robust).abs() < 1e-8,
                "t={t} {m:?}: {}",
                r.values[0]
            );
            let o = run(
                &mdp,
                "sa-rect-l1",
                t,
                Support::Nominal,
                Nature::Optimistic,
                m,
            );
            assert!(
                (o.values[0] - optimistic).abs() < 1e-8,
                "t={t} {m:?}: {}",
                o.values[0]
            );
        }
    }
}

/// Nominal optimum by brute force: every deterministic policy, values by Gaussian elimination.
fn brute_force(mdp: &Mdp) -> Vec<f64> {
    let (ns, na) = (mdp.n_states(), mdp.n_actions());
    let p = mdp.kernel().to_dense();
    let c = mdp.cost();
    let g = mdp.gamma();
    let mut best = vec![f64::INFINITY; ns];
    let total = na.pow(ns as u32);
    for code in 0..total {
        let mut pol = vec![0usize; ns];
        let mut x = code;
        for s in 0..ns {
            pol[s] = x % na;
            x /= na;
        }
        // (I − γ P) v = c, row-major augmented matrix.
        let mut m = vec![0.0; ns * (ns + 1)];
        for s in 0..ns {
            let a = pol[s];
            for t in 0..ns {
                m[s * (ns + 1) + t] = f64::from(s == t) - g * p[(s * na + a) * ns + t];
            }
            m[s * (ns + 1) + ns] = c[s * na + a];
        }
        for col in 0..ns {
            let piv = (col..ns)
                .max_by(|&i, &j| {
                    m[i * (ns + 1) + col]
                        .abs()
                        .total_cmp(&m[j * (ns + 1) + col].abs())
                })
                .unwrap();
            for k in 0..=ns {
                m.swap(col * (ns + 1) + k, piv * (ns + 1) + k);
            }
            for i in 0..ns {
                if i != col {
                    let f = m[i * (ns + 1) + col] / m[col * (ns + 1) + col];
                    for k in col..=ns {
                        m[i * (ns + 1) + k] -= f * m[col * (ns + 1) + k];
                    }
                }
            }
        }
        for s in 0..ns {
            best[s] = best[s].min(m[s * (ns + 1) + ns] / m[s * (ns + 1) + s]);
        }
    }
    best
}

#[test]
fn radius_zero_is_the_nominal_optimum() {
    let mdp = random_mdp(7, 5, 3, 0.9);
    let want = brute_force(&mdp);
    for set in SET_NAMES {
        for m in METHODS {
            let r = run(&mdp, set, 0.0, Support::Full, Nature::Adversarial, m);
            assert!(
                rel_err(&r.values, &want) < 1e-9,
                "{set} {m:?}: {:?} vs {want:?}",
                r.values
            );
        }
    }
}

#[test]
fn s_rect_equals_sa_rect_with_one_action() {
    let mdp = random_mdp(11, 6, 1, 0.9);
    for (s, sa) in [
        ("s-rect-l1", "sa-rect-l1"),
        ("s-rect-linf", "sa-rect-linf"),
        ("s-rect-l2", "sa-rect-l2"),
    ] {
        for t in [0.05, 0.3] {
            let a = run(
                &mdp,
                s,
                t,
                Support::Full,
                Nature::Adversarial,
                DpMethod::PartialPolicyIteration,
            );
            let b = run(
                &mdp,
                sa,
                t,
                Support::Full,
                Nature::Adversarial,
                DpMethod::PartialPolicyIteration,
            );
            assert!(
                rel_err(&a.values, &b.values) < 1e-9,
                "{s} t={t}: {:?} vs {:?}",
                a.values,
                b.values
            );
        }
    }
}

#[test]
fn robust_values_are_monotone_in_the_radius() {
    let mdp = random_mdp(5, 5, 3, 0.9);
    for set in [
        "sa-rect-l1",
        "s-rect-l1",
        "sa-rect-linf",
        "s-rect-linf",
        "sa-rect-l2",
        "s-rect-l2",
        "sa-rect-kl",
    ] {
        let mut prev: Option<Vec<f64>> = None;
        for t in [0.0, 0.02, 0.1, 0.3, 0.8] {
            let r = run(
                &mdp,
                set,
                t,
                Support::Full,
                Nature::Adversarial,
                DpMethod::PartialPolicyIteration,
            );
            let o = run(
                &mdp,
                set,
                t,
                Support::Full,
                Nature::Optimistic,
                DpMethod::PartialPolicyIteration,
            );
            if let Some(p) = &prev {
                // Costs: robust values rise with the radius.
                for s in 0..5 {
                    assert!(r.values[s] >= p[s] - 1e-9, "{set} t={t} s={s}");
                }
            }
            for s in 0..5 {
                assert!(
                    o.values[s] <= r.values[s] + 1e-9,
                    "{set} t={t}: optimistic above robust"
                );
            }
            prev = Some(r.values);
        }
    }
}

#[test]
fn every_method_agrees_on_random_models() {
    for (seed, set) in [
        (1, "s-rect-l1"),
        (2, "sa-rect-l1"),
        (3, "s-rect-linf"),
        (4, "s-rect-l2"),
        (5, "sa-rect-kl"),
        (6, "sa-rect-linf"),
    ] {
        let mdp = random_mdp(seed, 6, 3, 0.95);
        let reference = run(
            &mdp,
            set,
            0.2,
            Support::Full,
            Nature::Adversarial,
            DpMethod::ValueIteration,
        );
        for m in METHODS {
            let r = run(&mdp, set, 0.2, Support::Full, Nature::Adversarial, m);
            let d = max_diff(&r.values, &reference.values);
            assert!(d < 2e-9, "{set} {m:?}: {d}");
        }
    }
}

#[test]
fn reward_sense_reports_reward_values() {
    // The same model as costs and as rewards: values are negatives of each other.
    let mdp = random_mdp(9, 4, 2, 0.9);
    let (ns, na) = (4, 2);
    let neg: Vec<f64> = mdp.cost().iter().map(|c| -c).collect();
    let rew = Mdp::from_dense(
        ns,
        na,
        0.9,
        mdp.initial().to_vec(),
        &mdp.kernel().to_dense(),
        &neg,
        Sense::Reward,
    )
    .unwrap();
    let a = run(
        &mdp,
        "s-rect-l1",
        0.2,
        Support::Full,
        Nature::Adversarial,
        DpMethod::PartialPolicyIteration,
    );
    let b = run(
        &rew,
        "s-rect-l1",
        0.2,
        Support::Full,
        Nature::Adversarial,
        DpMethod::PartialPolicyIteration,
    );
    for s in 0..ns {
        assert!((a.values[s] + b.values[s]).abs() < 1e-9);
    }
}

#[test]
fn not_converging_is_reported() {
    let mdp = random_mdp(3, 5, 2, 0.99);
    let set = build(
        "s-rect-l1",
        mdp.kernel(),
        &Radius::Scalar(0.1),
        Support::Full,
        0.0,
    )
    .unwrap();
    let settings = DpSettings {
        method: DpMethod::ValueIteration,
        max_iterations: 5,
        ..DpSettings::default()
    };
    let r = solve(
        RobustMdp::new(&mdp, set.as_ref(), Nature::Adversarial),
        settings,
    )
    .unwrap();
    assert_eq!(r.status, Status::MaxIterations);
    assert!(r.message.contains("did not converge"), "{}", r.message);
    assert!(r.error_bound > 1e-6);
}

#[test]
fn results_do_not_depend_on_the_thread_count() {
    // Large enough for parallel sweeps (≥ 64 states), dense and sparse rows, both set kinds.
    let dense = random_mdp(12, 70, 3, 0.9);
    let sparse = rrl::model::generators::garnet(200, 3, 5, 0.9, 3);
    let cases = [
        ("s-rect-l1", DpMethod::ValueIteration),
        ("sa-rect-l1", DpMethod::ValueIteration),
        ("s-rect-l1", DpMethod::PartialPolicyIteration),
        ("s-rect-linf", DpMethod::PartialPolicyIteration),
        ("s-rect-l2", DpMethod::PartialPolicyIteration),
        ("sa-rect-kl", DpMethod::PartialPolicyIteration),
    ];
    for (mdp, support) in [(&dense, Support::Full), (&sparse, Support::Nominal)] {
        for (set, m) in cases {
            let runs: Vec<DpResult> = [1, 2]
                .iter()
                .map(|&t| {
                    let pool = rayon::ThreadPoolBuilder::new()
                        .num_threads(t)
                        .build()
                        .unwrap();
                    pool.install(|| run(mdp, set, 0.2, support, Nature::Adversarial, m))
                })
                .collect();
            let bits = |r: &DpResult| {
                let b = |x: &[f64]| x.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
                (b(&r.values), b(r.kernel.values()), b(&r.policy))
            };
            assert!(
                bits(&runs[0]) == bits(&runs[1]),
                "{set} {m:?}: 1 and 2 threads differ"
            );
            assert_eq!(runs[0].iterations, runs[1].iterations);
        }
    }
}

#[test]
fn a_tolerance_below_double_precision_ends_stalled() {
    // s-rect L2 (bisection on its level, accurate to rounding) with γ = 0.999 and a tolerance
    // of 1e-13: the guarantee γ/(1−γ)·residual cannot get there in double precision, so the
    // residual stops falling and the solve says so instead of running to max_iterations.
    let mdp = random_mdp(61, 5, 2, 0.999);
    let set = build(
        "s-rect-l2",
        mdp.kernel(),
        &Radius::Scalar(0.1),
        Support::Full,
        0.0,
    )
    .unwrap();
    // (Value iteration stalls the same way after about 27,000 iterations: too slow for a test.)
    let m = DpMethod::PartialPolicyIteration;
    let settings = DpSettings {
        method: m,
        tolerance: 1e-13,
        ..DpSettings::default()
    };
    let r = solve(
        RobustMdp::new(&mdp, set.as_ref(), Nature::Adversarial),
        settings,
    )
    .unwrap();
    assert_eq!(r.status, Status::Stalled, "{m:?}: {}", r.message);
    assert!(r.iterations < 1_000, "{m:?}: {} iterations", r.iterations);
    assert!(r.message.contains("did not converge"), "{}", r.message);
}

/// Every way robust MPI evaluates its greedy policies (nature held fixed in linear sweeps, the
/// default; adaptive robust sweeps; a fixed number of robust sweeps) converges to value
/// iteration's robust values, for adversarial and optimistic nature and every set family.
#[test]
fn every_mpi_inner_evaluation_reaches_the_robust_values() {
    use rrl::solve::robust_dp::MpiInner;
    for (seed, set) in [
        (11, "s-rect-l1"),
        (12, "sa-rect-l1"),
        (13, "s-rect-linf"),
        (14, "s-rect-l2"),
        (15, "sa-rect-kl"),
    ] {
        let mdp = random_mdp(seed, 8, 3, 0.95);
        for nature in [Nature::Adversarial, Nature::Optimistic] {
            let reference = run(
                &mdp,
                set,
                0.3,
                Support::Full,
                nature,
                DpMethod::ValueIteration,
            );
            let s = build(set, mdp.kernel(), &Radius::Scalar(0.3), Support::Full, 0.0).unwrap();
            for inner in [MpiInner::FixedNature, MpiInner::Adaptive, MpiInner::Fixed] {
                let settings = DpSettings {
                    method: DpMethod::ModifiedPolicyIteration,
                    mpi_inner: inner,
                    nature,
                    tolerance: 1e-9,
                    ..DpSettings::default()
                };
                let r = solve(RobustMdp::new(&mdp, s.as_ref(), nature), settings).unwrap();
                assert_eq!(
                    r.status,
                    Status::Converged,
                    "{set} {inner:?}: {}",
                    r.message
                );
                let d = max_diff(&r.values, &reference.values);
                assert!(d < 2e-9, "{set} {nature:?} {inner:?}: {d}");
            }
        }
    }
}

/// A random sparse model of `ns` states and 3 actions whose rows have 2-5 next states, with a
/// cost on every transition (rows of uneven costs) and an unavailable action in every
/// seventh state.
fn transition_cost_model(seed: u64, ns: usize) -> Mdp {
    let mut r = rng(seed);
    let mut b = MdpBuilder::new(ns, 3, Sense::Cost);
    for s in 0..ns {
        for a in 0..3 {
            if s % 7 == 3 && a == 1 {
                b.mark_unavailable(s, a);
                continue;
            }
            let k = 2 + (unif(&mut r) * 4.0) as usize;
            let p = distribution(&mut r, k);
            for (j, q) in p.into_iter().enumerate() {
                let next = (s * 31 + a * 7 + j * 13 + (unif(&mut r) * 5.0) as usize) % ns;
                b.add_transition_with_cost(s, a, next, q, 2.0 * unif(&mut r) - 0.5);
            }
            b.set_cost(s, a, unif(&mut r));
        }
    }
    b.gamma(0.93).build().unwrap()
}

/// Nature's response to [`PolicyValues::responds_to`] is the worst kernel that robust policy
/// evaluation reports, bit for bit (what `rrl certify` relies on when it lets that kernel go
/// and builds it again): every set, both supports, with and without costs on transitions, on
/// one thread and on two (the parallel sweep); and the kernel is not the nominal one.
///
/// [`PolicyValues::responds_to`]: rrl::robust::PolicyValues::responds_to
#[test]
fn nature_responds_to_its_values_with_the_reported_kernel() {
    use rrl::robust::{BellmanWorkspace, LinearEval};
    let bits = |x: &[f64]| x.iter().map(|a| a.to_bits()).collect::<Vec<_>>();
    let models = [
        ("dense", random_mdp(41, 6, 3, 0.9)),
        ("transition costs", transition_cost_model(42, 300)),
        (
            "garnet",
            rrl::model::generators::garnet(400, 3, 6, 0.95, 43),
        ),
    ];
    let mut checked = 0;
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            for (model, mdp) in &models {
                let pi = random_policy(44, mdp.n_states(), mdp.n_actions());
                for set_name in SET_NAMES {
                    for support in [Support::Full, Support::Nominal] {
                        let set = build(set_name, mdp.kernel(), &Radius::Scalar(0.3), support, 0.0)
                            .unwrap();
                        let rm = RobustMdp::new(mdp, set.as_ref(), Nature::Adversarial);
                        let pv = rm
                            .policy_values(
                                &pi,
                                1e-12,
                                1000,
                                &mut BellmanWorkspace::default(),
                                &mut LinearEval::default(),
                            )
                            .unwrap();
                        let what = format!("{model} {set_name} {support:?}, {threads} thread(s)");
                        let again =
                            rm.respond(&pi, &pv.responds_to, &mut BellmanWorkspace::default());
                        assert_eq!(bits(pv.kernel.values()), bits(again.values()), "{what}");
                        if set_name != "none" {
                            assert_ne!(pv.kernel.values(), mdp.kernel().values(), "{what}");
                        }
                        checked += 1;
                    }
                }
            }
        });
    }
    assert_eq!(checked, 2 * 3 * SET_NAMES.len() * 2);
}
