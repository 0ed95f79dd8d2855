//! Every set of SPEC §3 against clarabel: worst-case oracles (LP / SOCP / exponential cone),
//! projections (QP with the same cones) plus the variational inequality for random feasible
//! points built independently of the projection, robust choices as saddle points, and the
//! invalid settings.

#![allow(clippy::needless_range_loop)]

mod common;

use common::conic::{Conic, Terms};
use common::*;
use rrl::ambiguity::{
    build, AmbiguityError, KernelRows, Objective, OracleScratch, Radius, RectangularSet, Support,
};
use rrl::model::{Mdp, MdpBuilder, Sense};

const SETS: [&str; 7] = [
    "sa-rect-l1",
    "s-rect-l1",
    "sa-rect-linf",
    "s-rect-linf",
    "sa-rect-l2",
    "s-rect-l2",
    "sa-rect-kl",
];

/// Row `(s, a)` of a random sparse model: 2..=ns distinct next states and their probabilities.
fn random_row(r: &mut rand_chacha::ChaCha8Rng, ns: usize) -> Vec<(usize, f64)> {
    let k = 2 + (r.next_u64() as usize) % (ns - 1);
    let mut next: Vec<usize> = (0..ns).collect();
    for i in 0..ns {
        let j = i + (r.next_u64() as usize) % (ns - i);
        next.swap(i, j);
    }
    let p = distribution(r, k);
    next[..k].iter().copied().zip(p).collect()
}

/// A model whose rows list 2..=ns next states (so `support = "nominal"` differs from full).
fn sparse_mdp(seed: u64, ns: usize, na: usize) -> Mdp {
    let mut r = rng(seed);
    let mut b = MdpBuilder::new(ns, na, Sense::Cost);
    for s in 0..ns {
        for a in 0..na {
            for (t, p) in random_row(&mut r, ns) {
                b.add_transition(s, a, t, p);
            }
            b.set_cost(s, a, unif(&mut r));
        }
    }
    b.gamma(0.9).build().unwrap()
}

use rand::Rng;

struct Case {
    set: Box<dyn RectangularSet>,
    name: &'static str,
    radius: Vec<f64>,
    floor: f64,
}

/// The sets on a few models, supports, floors and per-block radii.
fn cases() -> Vec<Case> {
    let mut out = Vec::new();
    let models = [
        (random_mdp(1, 5, 3, 0.9), Support::Full),
        (sparse_mdp(2, 6, 3), Support::Nominal),
        (sparse_mdp(3, 5, 2), Support::Full),
    ];
    for (mi, (mdp, support)) in models.iter().enumerate() {
        for name in SETS {
            let by_state = name.starts_with("s-");
            let blocks = if by_state {
                mdp.n_states()
            } else {
                mdp.n_states() * mdp.n_actions()
            };
            let mut r = rng(100 + mi as u64);
            let scale = if name.ends_with("kl") {
                0.3
            } else if name.ends_with("linf") {
                0.15
            } else {
                0.4
            };
            let radius: Vec<f64> = (0..blocks).map(|_| scale * (0.05 + unif(&mut r))).collect();
            let floor = if mi == 0 && !name.ends_with("kl") {
                0.01
            } else {
                0.0
            };
            let set = build(
                name,
                mdp.kernel(),
                &Radius::PerBlock(radius.clone()),
                *support,
                floor,
            )
            .unwrap();
            out.push(Case {
                set,
                name,
                radius,
                floor,
            });
        }
    }
    out
}

/// Adds state `s`'s constraints to `cp`, with `x` the variables `0..n` over the state's
/// entries (pattern order). `rows` are the state's row ranges relative to its first entry.
fn add_set(cp: &mut Conic, c: &Case, s: usize) {
    let p = c.set.pattern().clone();
    let na = p.n_actions();
    let x0 = c.set.nominal().values();
    let base = p.state_rows(s).start;
    let rows: Vec<std::ops::Range<usize>> = (0..na)
        .map(|a| p.row(s, a).start - base..p.row(s, a).end - base)
        .collect();
    let radius = |a: usize| {
        if c.name.starts_with("s-") {
            c.radius[s]
        } else {
            c.radius[s * na + a]
        }
    };
    for r in &rows {
        cp.eq(r.clone().map(|j| (j, 1.0)).collect(), 1.0);
        for j in r.clone() {
            cp.le(vec![(j, -1.0)], -c.floor);
        }
    }
    let by_state = c.name.starts_with("s-");
    if c.name.ends_with("l1") || c.name.ends_with("linf") {
        let l1 = c.name.ends_with("l1");
        let mut state_terms: Terms = Vec::new();
        for (a, r) in rows.iter().enumerate() {
            let mut row_terms: Terms = Vec::new();
            let e = if l1 { None } else { Some(cp.var()) };
            for j in r.clone() {
                let d = match e {
                    Some(e) => e,
                    None => {
                        let d = cp.var();
                        row_terms.push((d, 1.0));
                        d
                    }
                };
                // |x_j − x0_j| ≤ d
                cp.le(vec![(j, 1.0), (d, -1.0)], x0[base + j]);
                cp.le(vec![(j, -1.0), (d, -1.0)], -x0[base + j]);
            }
            if let Some(e) = e {
                row_terms.push((e, 1.0));
            }
            if by_state {
                state_terms.extend(row_terms);
            } else {
                cp.le(row_terms, radius(a));
            }
        }
        if by_state {
            cp.le(state_terms, c.radius[s]);
        }
    } else if c.name.ends_with("l2") {
        let blocks: Vec<Vec<usize>> = if by_state {
            vec![(0..rows.last().unwrap().end).collect()]
        } else {
            rows.iter().map(|r| r.clone().collect()).collect()
        };
        for (a, blk) in blocks.iter().enumerate() {
            let mut cone = vec![(Vec::new(), radius(a))];
            for &j in blk {
                cone.push((vec![(j, -1.0)], -x0[base + j]));
            }
            cp.soc(cone);
        }
    } else {
        // KL: x_j log(x_j/q_j) ≤ τ_j ⇔ (−τ_j, x_j, q_j) ∈ K_exp; zero where q_j = 0.
        for (a, r) in rows.iter().enumerate() {
            let mut taus: Terms = Vec::new();
            for j in r.clone() {
                let q = x0[base + j];
                if q <= 0.0 {
                    cp.eq(vec![(j, 1.0)], 0.0);
                    continue;
                }
                let t = cp.var();
                taus.push((t, 1.0));
                cp.exp([
                    (vec![(t, 1.0)], 0.0),
                    (vec![(j, -1.0)], 0.0),
                    (Vec::new(), q),
                ]);
            }
            cp.le(taus, radius(a));
        }
    }
}

/// Clarabel's projection of `y` onto state `s`'s part of the set (the state's entries).
fn clarabel_projection(c: &Case, s: usize, y: &[f64]) -> Vec<f64> {
    let rows = c.set.pattern().state_rows(s);
    let mut cp = Conic::new(rows.len());
    for k in rows.clone() {
        cp.p_diag[k - rows.start] = 1.0;
        cp.q[k - rows.start] = -y[k];
    }
    add_set(&mut cp, c, s);
    cp.solve().0
}

#[test]
fn oracles_agree_with_clarabel() {
    let mut checked = 0;
    for (ci, c) in cases().iter().enumerate() {
        let p = c.set.pattern().clone();
        let (ns, na) = (p.n_states(), p.n_actions());
        let mut r = rng(500 + ci as u64);
        for trial in 0..4 {
            let s = trial % ns;
            let v: Vec<f64> = (0..ns).map(|_| 2.0 * unif(&mut r) - 1.0).collect();
            let w = if trial == 0 {
                (0..na).map(|a| f64::from(a == 0)).collect()
            } else {
                distribution(&mut r, na)
            };
            let mut xi = c.set.nominal().values().to_vec();
            // The oracle sees only the state's own entries (as a parallel sweep gives it).
            let own = c.set.pattern().state_rows(s);
            let got = c.set.worst_case(
                s,
                &w,
                Objective::new(&v),
                &mut KernelRows::window(own.start, &mut xi[own]),
                &mut OracleScratch::default(),
            );
            assert!(
                c.set.contains(&xi, 1e-9),
                "{} case {ci}: oracle point outside the set",
                c.name
            );
            let base = p.state_rows(s).start;
            let n = p.state_rows(s).len();
            let value: f64 = (0..na)
                .map(|a| {
                    w[a] * p
                        .row(s, a)
                        .map(|k| xi[k] * v[p.cols()[k] as usize])
                        .sum::<f64>()
                })
                .sum();
            assert!(
                (value - got).abs() < 1e-12,
                "{}: returned value {got} vs its point {value}",
                c.name
            );
            let mut cp = Conic::new(n);
            for a in 0..na {
                for k in p.row(s, a) {
                    cp.q[k - base] = -w[a] * v[p.cols()[k] as usize];
                }
            }
            add_set(&mut cp, c, s);
            let (_, obj) = cp.solve();
            assert!(
                (got + obj).abs() < 1e-7,
                "{} case {ci} trial {trial}: rrl {got} vs clarabel {}",
                c.name,
                -obj
            );
            checked += 1;
        }
    }
    assert_eq!(checked, 3 * SETS.len() * 4);
}

/// `x0 + λ (z − x0)` for a random floored distribution `z` per row, with one `λ` per block small
/// enough for the block's radius (each distance is convex in `λ` and 0 at `λ = 0`).
fn feasible_point(c: &Case, r: &mut rand_chacha::ChaCha8Rng) -> Vec<f64> {
    let p = c.set.pattern().clone();
    let x0 = c.set.nominal().values();
    let (ns, na) = (p.n_states(), p.n_actions());
    let mut z = x0.to_vec();
    let mut target = x0.to_vec();
    for s in 0..ns {
        for a in 0..na {
            let row = p.row(s, a);
            let support: Vec<usize> = row
                .clone()
                .filter(|&k| !c.name.ends_with("kl") || x0[k] > 0.0)
                .collect();
            let d = distribution(r, support.len());
            let m = 1.0 - c.floor * row.len() as f64;
            for k in row.clone() {
                target[k] = c.floor;
            }
            for (i, &k) in support.iter().enumerate() {
                target[k] += m * d[i];
            }
        }
    }
    let dist = |x: &[f64], s: usize, a: Option<usize>| -> f64 {
        let rows: Vec<usize> = match a {
            Some(a) => vec![a],
            None => (0..na).collect(),
        };
        let mut tot = 0.0;
        for a in rows {
            let row = p.row(s, a);
            let d = row.clone().map(|k| (x[k] - x0[k]).abs());
            tot += if c.name.ends_with("l1") {
                d.sum()
            } else if c.name.ends_with("linf") {
                d.fold(0.0, f64::max)
            } else if c.name.ends_with("l2") {
                row.clone().map(|k| (x[k] - x0[k]).powi(2)).sum::<f64>()
            } else {
                row.clone()
                    .filter(|&k| x[k] > 0.0)
                    .map(|k| x[k] * (x[k] / x0[k]).ln())
                    .sum()
            };
        }
        if c.name.ends_with("l2") {
            tot.sqrt()
        } else {
            tot
        }
    };
    let by_state = c.name.starts_with("s-");
    for s in 0..ns {
        let blocks: Vec<Option<usize>> = if by_state {
            vec![None]
        } else {
            (0..na).map(Some).collect()
        };
        for blk in blocks {
            let rad = match blk {
                None => c.radius[s],
                Some(a) => c.radius[s * na + a],
            };
            let full = dist(&target, s, blk);
            let lam = (rad * unif(r) / full.max(1e-300)).min(1.0);
            let acts: Vec<usize> = match blk {
                Some(a) => vec![a],
                None => (0..na).collect(),
            };
            for a in acts {
                for k in p.row(s, a) {
                    z[k] = x0[k] + lam * (target[k] - x0[k]);
                }
            }
        }
    }
    z
}

#[test]
fn projections_agree_with_clarabel_and_satisfy_the_variational_inequality() {
    for (ci, c) in cases().iter().enumerate() {
        let p = c.set.pattern().clone();
        let ns = p.n_states();
        let mut r = rng(900 + ci as u64);
        let x0 = c.set.nominal().values();
        for trial in 0..2 {
            let scale = [0.3, 1.5][trial];
            let y: Vec<f64> = x0
                .iter()
                .map(|&x| x + scale * (unif(&mut r) - 0.5))
                .collect();
            let mut x = y.clone();
            c.set.project(&mut x);
            assert!(
                c.set.contains(&x, 1e-9),
                "{} case {ci}: projection outside the set",
                c.name
            );
            for s in 0..ns {
                let rows = p.state_rows(s);
                let sol = clarabel_projection(c, s, &y);
                let d = rows
                    .clone()
                    .map(|k| (sol[k - rows.start] - x[k]).abs())
                    .fold(0.0, f64::max);
                let ours: f64 = rows.clone().map(|k| (x[k] - y[k]).powi(2)).sum();
                let theirs: f64 = rows
                    .clone()
                    .map(|k| (sol[k - rows.start] - y[k]).powi(2))
                    .sum();
                // Unique minimizer: ours is feasible, so it must be no farther than clarabel's.
                assert!(
                    ours <= theirs + 1e-9,
                    "{} case {ci} state {s}: ours {ours} vs clarabel {theirs}",
                    c.name
                );
                assert!(d < 1e-5, "{} case {ci} state {s}: projection differs from clarabel by {d} (ours {ours}, clarabel {theirs})", c.name);
            }
            for _ in 0..50 {
                let z = feasible_point(c, &mut r);
                assert!(
                    c.set.contains(&z, 1e-9),
                    "{} case {ci}: test point outside the set",
                    c.name
                );
                let vi: f64 = (0..x.len()).map(|k| (y[k] - x[k]) * (z[k] - x[k])).sum();
                assert!(
                    vi <= 1e-9,
                    "{} case {ci}: variational inequality {vi}",
                    c.name
                );
            }
        }
    }
}

#[test]
fn robust_choices_are_saddle_points() {
    let mut mixed = 0;
    for (ci, c) in cases().iter().enumerate() {
        let p = c.set.pattern().clone();
        let (ns, na) = (p.n_states(), p.n_actions());
        let mut r = rng(1300 + ci as u64);
        let gamma = 0.9;
        for s in 0..ns {
            let v: Vec<f64> = (0..ns).map(|_| 3.0 * unif(&mut r)).collect();
            let cost: Vec<f64> = (0..na).map(|_| 0.3 * unif(&mut r)).collect();
            let mut pi = vec![0.0; na];
            let mut xi = c.set.nominal().values().to_vec();
            let mut sc = OracleScratch::default();
            let value = c.set.robust_choice(
                s,
                &cost,
                gamma,
                Objective::new(&v),
                &mut pi,
                &mut KernelRows::whole(&mut xi),
                &mut sc,
            );
            assert!(c.set.contains(&xi, 1e-9));
            assert!((pi.iter().sum::<f64>() - 1.0).abs() < 1e-12 && pi.iter().all(|&x| x >= 0.0));
            if pi.iter().filter(|&&x| x > 1e-6).count() > 1 {
                mixed += 1;
            }
            // The agent cannot beat the value against ξ*.
            let q = |a: usize| {
                cost[a]
                    + gamma
                        * p.row(s, a)
                            .map(|k| xi[k] * v[p.cols()[k] as usize])
                            .sum::<f64>()
            };
            let best = (0..na).map(q).fold(f64::INFINITY, f64::min);
            assert!(
                (best - value).abs() < 1e-7,
                "{} case {ci} s={s}: best response to ξ* {best} vs value {value}",
                c.name
            );
            // Nature cannot beat the value against π* (clarabel).
            let base = p.state_rows(s).start;
            let mut cp = Conic::new(p.state_rows(s).len());
            for a in 0..na {
                for k in p.row(s, a) {
                    cp.q[k - base] = -pi[a] * gamma * v[p.cols()[k] as usize];
                }
            }
            add_set(&mut cp, c, s);
            let (_, obj) = cp.solve();
            let nature = pi.iter().zip(&cost).map(|(a, b)| a * b).sum::<f64>() - obj;
            assert!(
                (nature - value).abs() < 1e-7,
                "{} case {ci} s={s}: nature's best {nature} vs value {value}",
                c.name
            );
        }
    }
    assert!(mixed > 0, "no randomized robust choice was exercised");
}

#[test]
fn invalid_settings_name_the_row() {
    let mdp = random_mdp(4, 3, 2, 0.9);
    let k = mdp.kernel();
    let e = build("s-rect-l1", k, &Radius::Scalar(-0.1), Support::Full, 0.0)
        .err()
        .unwrap();
    assert!(matches!(e, AmbiguityError::Radius { .. }));
    assert!(e.to_string().contains("state 0"), "{e}");
    let e = build(
        "sa-rect-linf",
        k,
        &Radius::PerBlock(vec![0.1, 0.1, 0.1, 0.1, 0.1, f64::NAN]),
        Support::Full,
        0.0,
    )
    .err()
    .unwrap();
    assert!(e.to_string().contains("(s=2, a=1)"), "{e}");
    let e = build(
        "sa-rect-l1",
        k,
        &Radius::PerBlock(vec![0.1; 4]),
        Support::Full,
        0.0,
    )
    .err()
    .unwrap();
    assert!(e.to_string().contains("6 radii needed"), "{e}");
    let e = build("sa-rect-l1", k, &Radius::Scalar(0.1), Support::Full, 0.5)
        .err()
        .unwrap();
    assert!(
        e.to_string().contains("(s=0, a=0)") && e.to_string().contains("floor"),
        "{e}"
    );
    let e = build("s-rect-linf", k, &Radius::Scalar(0.1), Support::Full, 0.2)
        .err()
        .unwrap();
    assert!(matches!(e, AmbiguityError::NominalOutside { .. }), "{e}");
    assert!(e.to_string().contains("outside its own set"), "{e}");
    let e = build("sa-rect-kl", k, &Radius::Scalar(0.1), Support::Full, 0.01)
        .err()
        .unwrap();
    assert!(e.to_string().contains("floor"), "{e}");
    let e = build("l7-ball", k, &Radius::Scalar(0.1), Support::Full, 0.0)
        .err()
        .unwrap();
    assert!(e.to_string().contains("unknown ambiguity set"), "{e}");
    let e = build("sa-rect-l1", k, &Radius::Scalar(0.1), Support::Full, -1.0)
        .err()
        .unwrap();
    assert!(e.to_string().contains("floor -1"), "{e}");
}

#[test]
fn membership_has_a_tolerance() {
    let mdp = random_mdp(4, 3, 2, 0.9);
    for name in SETS {
        let set = build(name, mdp.kernel(), &Radius::Scalar(0.1), Support::Full, 0.0).unwrap();
        let x0 = set.nominal().values().to_vec();
        assert!(set.contains(&x0, 0.0), "{name}: nominal outside");
        let mut far = x0.clone();
        let row = set.pattern().row(0, 0);
        far[row.start] += 0.5;
        far[row.start + 1] -= 0.5;
        assert!(!set.contains(&far, 1e-9), "{name}: a far point inside");
        let mut bad = x0.clone();
        bad[row.start] += 1e-6;
        assert!(
            !set.contains(&bad, 1e-9) && set.contains(&bad, 1e-5),
            "{name}: tolerance"
        );
    }
}

/// A sparse model with a random cost on every listed transition; returns the model and the
/// costs by `(s, a, s')` (for the independent check).
fn transition_cost_mdp(
    seed: u64,
    ns: usize,
    na: usize,
) -> (Mdp, std::collections::HashMap<(usize, usize, usize), f64>) {
    let mut r = rng(seed);
    let mut b = MdpBuilder::new(ns, na, Sense::Cost);
    let mut costs = std::collections::HashMap::new();
    for s in 0..ns {
        for a in 0..na {
            for (t, p) in random_row(&mut r, ns) {
                let c = 2.0 * unif(&mut r) - 0.5;
                b.add_transition_with_cost(s, a, t, p, c);
                costs.insert((s, a, t), c);
            }
        }
    }
    (b.gamma(0.9).build().unwrap(), costs)
}

#[test]
fn robust_values_with_transition_costs_solve_the_bellman_equation_by_clarabel() {
    use rrl::robust::{Nature, RobustMdp};
    use rrl::solve::robust_dp::{solve, DpMethod, DpSettings};
    let (mdp, costs) = transition_cost_mdp(77, 5, 2);
    let (ns, na) = (mdp.n_states(), mdp.n_actions());
    let mut checked = 0;
    for name in ["sa-rect-l1", "s-rect-l1", "sa-rect-linf", "sa-rect-kl"] {
        for support in [Support::Nominal, Support::Full] {
            let by_state = name.starts_with("s-");
            let blocks = if by_state { ns } else { ns * na };
            let t = if name.ends_with("kl") { 0.2 } else { 0.3 };
            let radius = vec![t; blocks];
            let set = build(name, mdp.kernel(), &Radius::Scalar(t), support, 0.0).unwrap();
            let c = Case {
                set,
                name,
                radius,
                floor: 0.0,
            };
            let mut values = Vec::new();
            for method in [
                DpMethod::ValueIteration,
                DpMethod::ModifiedPolicyIteration,
                DpMethod::PartialPolicyIteration,
            ] {
                let settings = DpSettings {
                    method,
                    tolerance: 1e-10,
                    ..DpSettings::default()
                };
                let r = solve(
                    RobustMdp::new(&mdp, c.set.as_ref(), Nature::Adversarial),
                    settings,
                )
                .unwrap();
                values.push(r.values);
            }
            for v in &values[1..] {
                assert!(
                    rel_err(v, &values[0]) < 1e-9,
                    "{name} {support:?}: methods differ"
                );
            }
            let v = &values[0];
            // T v by clarabel: per state, max over nature of min over actions (minimax) of
            // Σ_{s'} ξ(s,a,s') (c(s,a,s') + γ v(s')), an unlisted next state costing 0.
            let p = c.set.pattern().clone();
            for s in 0..ns {
                let base = p.state_rows(s).start;
                let z = |k: usize, a: usize| {
                    let t = p.cols()[k] as usize;
                    costs.get(&(s, a, t)).copied().unwrap_or(0.0) + 0.9 * v[t]
                };
                let tv = if by_state {
                    let mut cp = Conic::new(p.state_rows(s).len());
                    let level = cp.var();
                    cp.q[level] = -1.0;
                    for a in 0..na {
                        let mut terms: Terms = vec![(level, 1.0)];
                        terms.extend(p.row(s, a).map(|k| (k - base, -z(k, a))));
                        cp.le(terms, 0.0);
                    }
                    add_set(&mut cp, &c, s);
                    -cp.solve().1
                } else {
                    (0..na)
                        .map(|a| {
                            let mut cp = Conic::new(p.state_rows(s).len());
                            for k in p.row(s, a) {
                                cp.q[k - base] = -z(k, a);
                            }
                            add_set(&mut cp, &c, s);
                            -cp.solve().1
                        })
                        .fold(f64::INFINITY, f64::min)
                };
                assert!(
                    (tv - v[s]).abs() < 2e-6,
                    "{name} {support:?} s={s}: rrl V = {} but clarabel T V = {tv}",
                    v[s]
                );
                checked += 1;
            }
        }
    }
    assert_eq!(checked, 4 * 2 * 5);
}

#[test]
fn every_set_stays_exact_with_floors() {
    // Floors 0, non-binding, binding and at the limit, on three models and both supports;
    // the case (uniform rows, s-rect-l2 0.2, floor 0.3) among them.
    let uniform = {
        let u = 1.0 / 3.0;
        let c = [1.0, 0.5, 0.2, 0.0, 0.3, 0.9];
        Mdp::from_dense(3, 2, 0.9, vec![1.0, 0.0, 0.0], &[u; 18], &c, Sense::Cost).unwrap()
    };
    let models = [
        (uniform, Support::Full),
        (random_mdp(21, 4, 2, 0.9), Support::Full),
        (sparse_mdp(22, 5, 2), Support::Nominal),
    ];
    let mut checked = 0;
    for (mi, (mdp, support)) in models.iter().enumerate() {
        let nominal = rrl::ambiguity::nominal_on_support(mdp.kernel(), *support).unwrap();
        let p = nominal.pattern().clone();
        let (ns, na) = (p.n_states(), p.n_actions());
        // The largest floor every row admits: 1/len and the smallest nominal entry.
        let fmax = (0..ns * na)
            .map(|r| {
                let row = p.row_ptr()[r]..p.row_ptr()[r + 1];
                let low = nominal.values()[row.clone()]
                    .iter()
                    .copied()
                    .fold(1.0, f64::min);
                low.min(1.0 / row.len() as f64)
            })
            .fold(1.0, f64::min);
        let floors = if mi == 0 {
            vec![0.0, 0.1, 0.3, 1.0 / 3.0]
        } else {
            vec![0.0, 0.25 * fmax, 0.9 * fmax, fmax]
        };
        for name in SETS {
            for &floor in &floors {
                let by_state = name.starts_with("s-");
                let radius = 0.2;
                let built = build(name, mdp.kernel(), &Radius::Scalar(radius), *support, floor);
                let set = match built {
                    Ok(s) => s,
                    Err(AmbiguityError::Unsupported { .. }) if name.ends_with("kl") => continue,
                    Err(e) => panic!("{name} floor {floor}: {e}"),
                };
                let blocks = if by_state { ns } else { ns * na };
                let c = Case {
                    set,
                    name,
                    radius: vec![radius; blocks],
                    floor,
                };
                let mut r = rng(3000 + mi as u64);
                let x0 = c.set.nominal().values().to_vec();
                for s in 0..ns {
                    let (v, w) = if mi == 0 && s == 1 {
                        // The case: the policy (0.05, 0.95) at the robust values.
                        (vec![2.547074, 1.838583, 2.347074], vec![0.05, 0.95])
                    } else {
                        let v: Vec<f64> = (0..ns).map(|_| 3.0 * unif(&mut r)).collect();
                        (v, distribution(&mut r, na))
                    };
                    let mut xi = x0.clone();
                    let got = c.set.worst_case(
                        s,
                        &w,
                        Objective::new(&v),
                        &mut KernelRows::whole(&mut xi),
                        &mut OracleScratch::default(),
                    );
                    let tag = format!("{name} model {mi} {support:?} floor {floor} s={s}");
                    for a in 0..na {
                        let row = p.row(s, a);
                        let sum: f64 = xi[row.clone()].iter().sum();
                        assert!((sum - 1.0).abs() < 1e-9, "{tag}: row {a} sums to {sum}");
                        assert!(
                            xi[row].iter().all(|&x| x >= floor - 1e-12),
                            "{tag}: row {a} below the floor"
                        );
                    }
                    assert!(
                        c.set.contains(&xi, 1e-9),
                        "{tag}: oracle point outside the set"
                    );
                    let dot = |x: &[f64]| -> f64 {
                        (0..na)
                            .map(|a| {
                                w[a] * p
                                    .row(s, a)
                                    .map(|k| x[k] * v[p.cols()[k] as usize])
                                    .sum::<f64>()
                            })
                            .sum()
                    };
                    assert!(got >= dot(&x0) - 1e-12, "{tag}: worst case below nominal");
                    let base = p.state_rows(s).start;
                    let mut cp = Conic::new(p.state_rows(s).len());
                    for a in 0..na {
                        for k in p.row(s, a) {
                            cp.q[k - base] = -w[a] * v[p.cols()[k] as usize];
                        }
                    }
                    add_set(&mut cp, &c, s);
                    let (_, obj) = cp.solve();
                    assert!(
                        (got + obj).abs() < 1e-7,
                        "{tag}: oracle {got} vs clarabel {}",
                        -obj
                    );
                    // The projection of a perturbed point, against clarabel's QP.
                    let y: Vec<f64> = x0.iter().map(|&x| x + 0.6 * (unif(&mut r) - 0.5)).collect();
                    let mut x = y.clone();
                    c.set.project(&mut x);
                    assert!(
                        c.set.contains(&x, 1e-9),
                        "{tag}: projection outside the set"
                    );
                    let rows = p.state_rows(s);
                    let sol = clarabel_projection(&c, s, &y);
                    let ours: f64 = rows.clone().map(|k| (x[k] - y[k]).powi(2)).sum();
                    let theirs: f64 = rows
                        .clone()
                        .map(|k| (sol[k - rows.start] - y[k]).powi(2))
                        .sum();
                    assert!(
                        ours <= theirs + 1e-9,
                        "{tag}: projection {ours} vs clarabel {theirs}"
                    );
                    checked += 1;
                }
            }
        }
    }
    assert!(checked > 150, "{checked} cases");
}
