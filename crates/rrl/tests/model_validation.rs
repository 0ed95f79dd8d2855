//! Every validation error names the offending place (issue: core model).

use rrl::model::craam;
use rrl::model::{Mdp, MdpBuilder, ModelError, Sense};
use rrl::utility::{Constrained, ConstraintForm, Shape, StateActionEntropy, Utility, UtilityError};

fn two_state() -> MdpBuilder {
    let mut b = MdpBuilder::new(2, 1, Sense::Cost).gamma(0.9);
    b.add_transition(0, 0, 1, 1.0).add_transition(1, 0, 0, 1.0);
    b
}

#[test]
fn row_that_does_not_sum_to_one() {
    let mut b = MdpBuilder::new(2, 2, Sense::Cost);
    b.add_transition(0, 0, 0, 1.0)
        .add_transition(0, 1, 0, 0.5)
        .add_transition(0, 1, 1, 0.47);
    b.add_transition(1, 0, 1, 1.0).add_transition(1, 1, 1, 1.0);
    let e = b.build().unwrap_err();
    assert!(
        matches!(
            e,
            ModelError::RowSum {
                state: 0,
                action: 1,
                ..
            }
        ),
        "{e:?}"
    );
    assert_eq!(e.to_string(), "row (s=0, a=1) sums to 0.97, not 1");
}

#[test]
fn row_tolerance_is_relative_and_configurable() {
    let mut b = MdpBuilder::new(1, 1, Sense::Cost);
    b.add_transition(0, 0, 0, 1.0 + 1e-7);
    assert!(b.clone().build().is_err());
    let m = b.row_tolerance(1e-6).build().unwrap();
    assert_eq!(m.kernel().values(), &[1.0]);
}

#[test]
fn negative_and_non_finite_probabilities() {
    for bad in [-0.1, f64::NAN, f64::INFINITY] {
        let mut b = MdpBuilder::new(2, 1, Sense::Cost);
        b.add_transition(0, 0, 0, 1.0)
            .add_transition(1, 0, 0, 1.1)
            .add_transition(1, 0, 1, bad);
        let e = b.build().unwrap_err();
        assert!(
            matches!(
                e,
                ModelError::Probability {
                    state: 1,
                    action: 0,
                    next: 1,
                    ..
                }
            ),
            "{e:?}"
        );
        assert!(e.to_string().contains("(s=1, a=0) -> s'=1"), "{e}");
    }
}

#[test]
fn gamma_outside_unit_interval() {
    for g in [1.0, -0.1, f64::NAN] {
        let e = two_state().gamma(g).build().unwrap_err();
        assert!(matches!(e, ModelError::Gamma(_)));
        assert!(e.to_string().contains("outside [0, 1)"), "{e}");
    }
}

#[test]
fn initial_that_is_not_a_distribution() {
    let e = two_state().initial(vec![0.5, 0.6]).build().unwrap_err();
    assert_eq!(e.to_string(), "initial distribution sums to 1.1, not 1");
    let e = two_state().initial(vec![1.5, -0.5]).build().unwrap_err();
    assert!(
        matches!(e, ModelError::InitialEntry { state: 1, .. }),
        "{e:?}"
    );
    let e = two_state().initial(vec![1.0]).build().unwrap_err();
    assert_eq!(
        e.to_string(),
        "initial distribution: expected 2 entries, got 1"
    );
}

#[test]
fn mismatched_dense_dimensions() {
    let e = Mdp::from_dense(
        2,
        1,
        0.9,
        vec![0.5, 0.5],
        &[1.0, 0.0, 0.0],
        &[0.0, 0.0],
        Sense::Cost,
    )
    .unwrap_err();
    assert_eq!(e.to_string(), "transitions: expected 4 entries, got 3");
    let e = Mdp::from_dense(
        2,
        1,
        0.9,
        vec![0.5, 0.5],
        &[1.0, 0.0, 0.0, 1.0],
        &[0.0],
        Sense::Cost,
    )
    .unwrap_err();
    assert_eq!(e.to_string(), "costs: expected 2 entries, got 1");
}

#[test]
fn index_out_of_range() {
    let mut b = two_state();
    b.add_transition(0, 0, 5, 0.0);
    let e = b.build().unwrap_err();
    assert!(
        e.to_string()
            .contains("(s=0, a=0) -> s'=5: next state index out of range (the model has 2)"),
        "{e}"
    );
}

#[test]
fn non_finite_cost() {
    let mut b = two_state();
    b.set_cost(1, 0, f64::NAN);
    let e = b.build().unwrap_err();
    assert!(
        e.to_string().starts_with("cost of (s=1, a=0) is NaN"),
        "{e}"
    );
}

#[test]
fn partial_action_sets_and_absorbing_state() {
    // State 2 never appears: absorbing with zero cost. State 1 lacks action 1: unavailable.
    let mut b = MdpBuilder::new(3, 2, Sense::Reward);
    b.add_transition_with_cost(0, 0, 2, 1.0, 4.0)
        .add_transition(0, 1, 1, 1.0);
    b.add_transition(1, 0, 0, 1.0);
    let m = b.clone().build().unwrap();
    assert!(m.is_available(1, 0) && !m.is_available(1, 1));
    assert_eq!(m.kernel().prob(1, 1, 1), 1.0, "a zero-cost self-loop");
    assert_eq!(m.cost()[3], 0.0);
    for a in 0..2 {
        assert_eq!(m.kernel().prob(2, a, 2), 1.0);
        assert_eq!(m.cost()[2 * 2 + a], 0.0);
        assert!(
            m.is_available(2, a),
            "an absorbing state keeps its (identical) actions"
        );
    }
    assert_eq!(m.cost()[0], -4.0, "reward 4 becomes internal cost -4");
    b.add_transition(1, 1, 1, 1.0);
    let m = b.build().unwrap();
    assert!(m.available().is_empty(), "every state offers every action");

    // A mask that marks an action with transitions unavailable is an error.
    let mut b = MdpBuilder::new(1, 2, Sense::Cost);
    b.add_transition(0, 0, 0, 1.0).add_transition(0, 1, 0, 1.0);
    b.mark_unavailable(0, 1);
    let e = b.build().unwrap_err();
    assert_eq!(
        e.to_string(),
        "action mask: (s=0, a=1) is marked unavailable but has transitions"
    );
}

#[test]
fn transition_costs_keep_every_row_and_their_expectation() {
    let mut b = MdpBuilder::new(2, 1, Sense::Cost);
    b.add_transition_with_cost(0, 0, 0, 0.25, 4.0)
        .add_transition_with_cost(0, 0, 1, 0.75, 8.0);
    b.add_transition(1, 0, 1, 1.0);
    let m = b.build().unwrap();
    assert_eq!(m.cost()[0], 0.25 * 4.0 + 0.75 * 8.0);
    let tc = m.transition_cost().expect("costs on transitions are kept");
    assert_eq!(tc.values(), &[4.0, 8.0, 0.0]);
    // A transition given once keeps its cost exactly (p·c/p would round), also at p = 0.
    let mut b = MdpBuilder::new(2, 1, Sense::Reward);
    b.add_transition_with_cost(0, 0, 0, 0.1, 0.3)
        .add_transition_with_cost(0, 0, 1, 0.9, 0.3)
        .add_transition_with_cost(1, 0, 0, 0.0, 7.0)
        .add_transition_with_cost(1, 0, 1, 1.0, 0.3);
    let m = b.build().unwrap();
    assert_eq!(
        m.transition_cost().unwrap().values(),
        &[-0.3, -0.3, -7.0, -0.3]
    );
    // A model with costs per pair only stores none.
    let mut b = MdpBuilder::new(1, 1, Sense::Cost);
    b.add_transition(0, 0, 0, 1.0).set_cost(0, 0, 3.0);
    assert!(b.build().unwrap().transition_cost().is_none());
}

/// Transitions may come in any order of pairs: the model is the one given pair by pair (bit
/// for bit), repeats of a next state add up, and a repeat's cost is the probability-weighted
/// average.
#[test]
fn transitions_in_any_pair_order_build_the_same_model() {
    // (s, a, next, p, cost): pair (0, 1) has a repeat of next state 2, with and without cost.
    let given: &[(usize, usize, usize, f64, Option<f64>)] = &[
        (0, 0, 1, 0.5, Some(1.0)),
        (0, 0, 2, 0.5, Some(3.0)),
        (0, 1, 2, 0.25, Some(2.0)),
        (0, 1, 0, 0.5, None),
        (0, 1, 2, 0.25, Some(6.0)),
        (1, 0, 1, 1.0, None),
        (1, 1, 0, 0.1, Some(1.0)),
        (1, 1, 2, 0.9, None),
        (2, 0, 2, 1.0, Some(0.5)),
    ];
    let build = |order: &[usize]| {
        let mut b = MdpBuilder::new(3, 2, Sense::Cost).gamma(0.9);
        for &i in order {
            let (s, a, t, p, c) = given[i];
            match c {
                Some(c) => b.add_transition_with_cost(s, a, t, p, c),
                None => b.add_transition(s, a, t, p),
            };
        }
        b.build().unwrap()
    };
    let in_order = build(&[0, 1, 2, 3, 4, 5, 6, 7, 8]);
    // Pairs interleaved; within pair (0, 1) the two entries for next state 2 keep their order.
    let shuffled = build(&[8, 4, 6, 0, 2, 5, 3, 7, 1]);
    // The first costs come after three transitions without one.
    let late_costs = build(&[5, 3, 7, 0, 1, 2, 4, 6, 8]);
    let k = in_order.kernel();
    let tc = in_order.transition_cost().unwrap().values().to_vec();
    for other in [&shuffled, &late_costs] {
        assert_eq!(k.values(), other.kernel().values());
        assert_eq!(k.pattern().cols(), other.kernel().pattern().cols());
        assert_eq!(in_order.cost(), other.cost());
        assert_eq!(tc, other.transition_cost().unwrap().values());
    }
    // Pair (0, 1): next 0 with 0.5 (no cost), next 2 with 0.25 + 0.25 and cost
    // (0.25·2 + 0.25·6)/0.5 = 4; pair (2, 1) is an unavailable self-loop.
    assert_eq!(k.pattern().cols()[k.pattern().row(0, 1)], [0, 2]);
    assert_eq!(k.values()[k.pattern().row(0, 1)], [0.5, 0.5]);
    assert_eq!(tc[k.pattern().row(0, 1)], [0.0, 4.0]);
    assert_eq!(in_order.cost()[1], 0.5 * 4.0);
    assert_eq!(in_order.cost()[0], 0.5 * 1.0 + 0.5 * 3.0);
    assert_eq!(k.pattern().cols()[k.pattern().row(2, 1)], [2]);
}

#[test]
fn craam_errors_name_the_line_and_field() {
    let e = craam::parse(
        "idstatefrom,idaction,idoutcome,idstateto,probability,reward\n0,0,0,0,1,0\n",
        0.9,
    )
    .unwrap_err();
    assert!(e.to_string().contains("line 1: column idoutcome"), "{e}");
    let e = craam::parse(
        "idstatefrom,idaction,idstateto,probability,reward\n0,0,0,1,0\n0,x,0,1,0\n",
        0.9,
    )
    .unwrap_err();
    assert_eq!(
        e.to_string(),
        "line 3: field idaction: \"x\" is not a non-negative integer"
    );
    let e = craam::parse("0,0,0,0.5,0\n", 0.9).unwrap_err();
    assert_eq!(e.to_string(), "row (s=0, a=0) sums to 0.5, not 1");
    // Rows with probability 0 stay in the pattern (nature may use them under support = nominal).
    let m = craam::parse("0,0,0,1,0\n0,0,1,0,0\n1,0,1,1,0\n", 0.9).unwrap();
    assert_eq!(m.kernel().pattern().row(0, 0).len(), 2);
}

#[test]
fn utility_domain_errors_name_the_place() {
    let shape = Shape::new(2, 2);
    let lam = [0.5, 0.0, 1.0, 0.5];
    let mut r = [0.0; 4];
    let e = StateActionEntropy::new()
        .pseudo_cost(shape, &lam, &mut r)
        .unwrap_err();
    assert!(
        matches!(
            e,
            UtilityError::Domain {
                state: 0,
                action: Some(1),
                ..
            }
        ),
        "{e:?}"
    );
    assert!(e.to_string().contains("λ(s=0, a=1) = 0e0"), "{e}");
    let c = Constrained::new(
        vec![0.0; 4],
        vec![(vec![1.0; 4], 5.0), (vec![1.0; 4], 1.0)],
        1.0,
        ConstraintForm::LogBarrier,
    );
    let e = c.value(shape, &lam).unwrap_err();
    assert!(
        matches!(e, UtilityError::Infeasible { index: 1, .. }),
        "{e:?}"
    );
    assert!(e.to_string().contains("constraint 1"), "{e}");
}

/// Files of several MiB are parsed in parallel chunks: errors still name their line in the
/// whole file, the first one in file order wins, and repeated next states add up in order
/// (an unsorted row, listed out of order across chunk boundaries, gives the sorted model).
#[test]
fn large_craam_files_keep_line_numbers_and_order() {
    let mut text = String::from("idstatefrom,idaction,idstateto,probability,reward\n");
    let n = 200_000; // about 4 MiB: several chunks
    for s in 0..n {
        // Two lines per state, the second next state first; a repeated half of the first.
        text.push_str(&format!("{s},0,{},0.5,1\n", (s + 1) % n));
        text.push_str(&format!("{s},0,{s},0.25,2\n{s},0,{s},0.25,4\n"));
    }
    let m = craam::parse(&text, 0.9).unwrap();
    let p = m.kernel().pattern();
    assert_eq!(m.n_states(), n);
    for s in [0, 1, 77_777, n - 1] {
        let row = p.row(s, 0);
        let cols: Vec<u32> = p.cols()[row.clone()].to_vec();
        let mut want = vec![s as u32, ((s + 1) % n) as u32];
        want.sort();
        want.dedup();
        assert_eq!(cols, want, "state {s}");
        let k_self = row.clone().find(|&k| p.cols()[k] as usize == s).unwrap();
        assert_eq!(m.kernel().values()[k_self], 0.5);
        // Rewards 2 and 4 with probability 0.25 each: the transition's reward is 3.
        let tc = m.transition_cost().unwrap().values();
        assert_eq!(-tc[k_self], 3.0, "state {s}");
    }
    let lines: Vec<&str> = text.lines().collect();
    let bad_at = 512_345; // 1-based line number of the first bad line
    let mut broken: Vec<String> = lines.iter().map(|l| l.to_string()).collect();
    broken[bad_at - 1] = "1,0,x,0.5,1".into();
    broken[bad_at + 50_000] = "1,0,1,0.5".into();
    let e = craam::parse(&(broken.join("\n") + "\n"), 0.9).unwrap_err();
    assert_eq!(
        e.to_string(),
        format!("line {bad_at}: field idstateto: \"x\" is not a non-negative integer")
    );
}
