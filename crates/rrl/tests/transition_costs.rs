//! Costs on transitions and partial action sets (SPEC §1): robust values against CRAAM's
//! published numbers and hand-derived closed forms, for every robust DP method.

#![allow(clippy::needless_range_loop)]

mod common;

use common::METHODS;
use rrl::ambiguity::{Support, SET_NAMES};
use rrl::model::craam;
use rrl::model::{Mdp, MdpBuilder, Sense};
use rrl::robust::Nature;
use rrl::solve::robust_dp::{DpMethod, DpResult};

fn run(mdp: &Mdp, set: &str, radius: f64, nature: Nature, m: DpMethod) -> DpResult {
    common::run(mdp, set, radius, Support::Nominal, nature, m)
}

/// Two states, one action: from either state to 0 (reward 1) or 1 (reward 2), ½ each.
fn coin_flip() -> Mdp {
    let text = "idstatefrom,idaction,idstateto,probability,reward\n\
                0,0,0,0.5,1\n0,0,1,0.5,2\n1,0,0,0.5,1\n1,0,1,0.5,2\n";
    craam::parse(text, 0.9).unwrap()
}

#[test]
fn coin_flip_reward_moves_with_the_mass() {
    let mdp = coin_flip();
    assert!(mdp.transition_cost().is_some());
    // Nominal: 1.5 / (1 − 0.9) = 15. Nature moving t/2 of mass to the reward-1 transition
    // (which also leads to the state of the same value) gets (1.5 − t/2)/(0.1), down to 1/0.1.
    for (t, robust, optimistic) in [
        (2.0, 10.0, 20.0),
        (1.0, 10.0, 20.0),
        (0.5, 12.5, 17.5),
        (0.0, 15.0, 15.0),
    ] {
        for set in ["sa-rect-l1", "s-rect-l1"] {
            for m in METHODS {
                let r = run(&mdp, set, t, Nature::Adversarial, m);
                for s in 0..2 {
                    assert!(
                        (r.values[s] - robust).abs() < 1e-7,
                        "{set} {m:?} t={t} V({s}) = {} vs {robust}",
                        r.values[s]
                    );
                }
                let r = run(&mdp, set, t, Nature::Optimistic, m);
                for s in 0..2 {
                    assert!(
                        (r.values[s] - optimistic).abs() < 1e-7,
                        "{set} {m:?} t={t} optimistic V({s}) = {} vs {optimistic}",
                        r.values[s]
                    );
                }
            }
        }
    }
}

#[test]
fn craam_l1_oracle_as_a_one_step_model() {
    // State 0 → 1..4 with p = (0.4, 0.3, 0.1, 0.2), rewards (1, 2, 5, 4) on the transitions;
    // states 1..4 terminal (absorbing with reward 0): V(0) is the oracle's value.
    let mut b = MdpBuilder::new(5, 1, Sense::Reward);
    for (i, (p, r)) in [(0.4, 1.0), (0.3, 2.0), (0.1, 5.0), (0.2, 4.0)]
        .into_iter()
        .enumerate()
    {
        b.add_transition_with_cost(0, 0, i + 1, p, r);
    }
    let mdp = b.gamma(0.9).build().unwrap();
    for (t, expect) in [(0.0, 2.3), (1.0, 1.1), (2.0, 1.0)] {
        for m in METHODS {
            let r = run(&mdp, "sa-rect-l1", t, Nature::Adversarial, m);
            assert!(
                (r.values[0] - expect).abs() < 1e-8,
                "{m:?} t={t}: {} vs {expect}",
                r.values[0]
            );
        }
    }
}

/// CRAAM's lottery as a CRAAM file: state 0 has two actions, states 1-4 one each.
const LOTTERY: &str = "idstatefrom,idaction,idstateto,probability,reward\n\
    0,0,1,0.5,0\n0,0,2,0.5,0\n0,1,3,0.5,0\n0,1,4,0.5,0\n\
    1,0,1,1,2\n2,0,2,1,3\n3,0,3,1,1\n4,0,4,1,4\n";

#[test]
fn lottery_with_partial_action_sets() {
    let mdp = craam::parse(LOTTERY, 0.9).unwrap();
    assert!(mdp.is_available(0, 1));
    for s in 1..5 {
        assert!(
            mdp.is_available(s, 0) && !mdp.is_available(s, 1),
            "state {s}"
        );
    }
    for (t, expect) in [(2.0, 18.0), (1.0, 18.0), (0.5, 20.25), (0.0, 22.5)] {
        for m in METHODS {
            let r = run(&mdp, "sa-rect-l1", t, Nature::Adversarial, m);
            assert!(
                (r.values[0] - expect).abs() < 1e-7,
                "{m:?} t={t}: {} vs {expect}",
                r.values[0]
            );
            // Unavailable actions are never chosen.
            for s in 1..5 {
                assert_eq!(r.policy[s * 2 + 1], 0.0, "{m:?} state {s}");
            }
        }
    }
    // s-rect κ = 1: the agent mixes (0.75, 0.25) and gets 19.125 (CRAAM's test).
    for m in METHODS {
        let r = run(&mdp, "s-rect-l1", 1.0, Nature::Adversarial, m);
        assert!(
            (r.values[0] - 19.125).abs() < 1e-7,
            "{m:?}: {}",
            r.values[0]
        );
        assert!((r.policy[0] - 0.75).abs() < 1e-7 && (r.policy[1] - 0.25).abs() < 1e-7);
        for s in 1..5 {
            assert_eq!(r.policy[s * 2 + 1], 0.0, "{m:?} state {s}");
        }
    }
}

#[test]
fn round_trips_keep_every_rows_reward_and_the_action_sets() {
    // The lottery with a reward on one transition of action 1 and the coin flip's rewards.
    let text = "idstatefrom,idaction,idstateto,probability,reward\n\
        0,0,1,0.5,0.0\n0,0,2,0.5,0.0\n0,1,3,0.5,0.25\n0,1,4,0.5,-1.5\n\
        1,0,1,1.0,2.0\n2,0,2,1.0,3.0\n3,0,3,1.0,1.0\n4,0,4,1.0,4.0\n";
    let mdp = craam::parse(text, 0.9).unwrap();
    let written = craam::write(&mdp);
    assert_eq!(written, text, "CRAAM → CRAAM keeps every line");
    let via_json = rrl::model::json::parse(&rrl::model::json::write(&mdp), None).unwrap();
    assert_eq!(craam::write(&via_json), text, "CRAAM → JSON → CRAAM");
    let dir = std::env::temp_dir().join(format!("rrl-npy-roundtrip-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for (name, bytes) in rrl::model::npy::write_dir(&mdp) {
        std::fs::write(dir.join(name), bytes).unwrap();
    }
    let via_npy = rrl::model::npy::read_dir(&dir, 0.9).unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
    assert_eq!(craam::write(&via_npy), text, "CRAAM → NumPy → CRAAM");
    // The robust value survives the trip (s-rect κ = 1 as above, plus the new rewards).
    let a = run(
        &mdp,
        "s-rect-l1",
        1.0,
        Nature::Adversarial,
        DpMethod::PartialPolicyIteration,
    );
    let b = run(
        &via_npy,
        "s-rect-l1",
        1.0,
        Nature::Adversarial,
        DpMethod::PartialPolicyIteration,
    );
    assert_eq!(a.values, b.values);
}

#[test]
fn a_row_of_zeros_needs_a_mask() {
    // Dense arrays: state 1 offers action 0 only.
    let p = [1.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0];
    let c = [1.0, 2.0, 3.0, 4.0];
    let e = Mdp::from_dense(2, 2, 0.9, vec![0.5, 0.5], &p, &c, Sense::Cost).unwrap_err();
    assert_eq!(e.to_string(), "row (s=1, a=1) sums to 0, not 1");
    let mask = [true, true, true, false];
    let m = Mdp::from_arrays(
        2,
        2,
        0.9,
        vec![0.5, 0.5],
        &p,
        rrl::model::DenseCost::PerPair(&c),
        Some(&mask),
        Sense::Cost,
    )
    .unwrap();
    assert!(!m.is_available(1, 1) && m.is_available(1, 0));
}

#[test]
fn an_unavailable_action_is_the_same_as_a_copy_of_an_offered_one() {
    // Duplicating a state's only action changes no robust value (the agent can put all its
    // weight on one copy and nature gains nothing from a row without weight), for every set.
    let partial = craam::parse(LOTTERY, 0.9).unwrap();
    let mut dup = String::from(LOTTERY);
    for (s, r) in [(1, 2), (2, 3), (3, 1), (4, 4)] {
        dup.push_str(&format!("{s},1,{s},1,{r}\n"));
    }
    let full = craam::parse(&dup, 0.9).unwrap();
    assert!(full.available().is_empty());
    for set in SET_NAMES.into_iter().filter(|&n| n != "none") {
        for m in METHODS {
            let a = run(&partial, set, 0.4, Nature::Adversarial, m);
            let b = run(&full, set, 0.4, Nature::Adversarial, m);
            for s in 0..5 {
                assert!(
                    (a.values[s] - b.values[s]).abs() < 1e-7,
                    "{set} {m:?} V({s}): {} vs {}",
                    a.values[s],
                    b.values[s]
                );
                if s > 0 {
                    assert_eq!(a.policy[s * 2 + 1], 0.0, "{set} {m:?} state {s}");
                }
            }
        }
    }
}
