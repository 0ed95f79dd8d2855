//! `s-rect-l2` and `sa-rect-l2` projections: feasibility and optimality by the variational
//! inequality ⟨y − x*, z − x*⟩ ≤ 1e-9 for feasible z built independently of the projection.

mod common;

use common::*;
use rrl::ambiguity::{AmbiguityError, AmbiguitySet, L2Ball, Radius, Support};

/// Feasible points: ξ⁰ plus a row-sum-zero direction, scaled into the ball and the simplex.
fn feasible(
    set: &L2Ball,
    r: &mut rand_chacha::ChaCha8Rng,
    kappa: f64,
    blocks_by_state: bool,
) -> Vec<f64> {
    let x0 = set.nominal().values().to_vec();
    let p = set.pattern().clone();
    let mut z = x0.clone();
    let blocks: Vec<Vec<std::ops::Range<usize>>> = if blocks_by_state {
        (0..p.n_states())
            .map(|s| (0..p.n_actions()).map(|a| p.row(s, a)).collect())
            .collect()
    } else {
        let mut v = Vec::new();
        for s in 0..p.n_states() {
            for a in 0..p.n_actions() {
                v.push(vec![p.row(s, a)]);
            }
        }
        v
    };
    for rows in blocks {
        let mut d = vec![0.0; x0.len()];
        for row in &rows {
            for k in row.clone() {
                d[k] = unif(r) - 0.5;
            }
            let m: f64 = row.clone().map(|k| d[k]).sum::<f64>() / row.len() as f64;
            for k in row.clone() {
                d[k] -= m;
            }
        }
        let norm = d.iter().map(|v| v * v).sum::<f64>().sqrt();
        let mut step = kappa * unif(r) / norm.max(1e-300);
        // Stay non-negative.
        for k in 0..d.len() {
            if d[k] < 0.0 {
                step = step.min(x0[k] / -d[k]);
            }
        }
        for k in 0..d.len() {
            z[k] += step * d[k];
        }
    }
    z
}

fn check(set: &L2Ball, kappa: f64, by_state: bool, seed: u64) {
    let mut r = rng(seed);
    let n = set.nominal().values().len();
    for trial in 0..50 {
        let scale = [0.01, 0.1, 1.0][trial % 3];
        let y: Vec<f64> = set
            .nominal()
            .values()
            .iter()
            .map(|v| v + scale * (unif(&mut r) - 0.5))
            .collect();
        let mut x = y.clone();
        set.project(&mut x);
        assert!(
            set.contains(&x, 1e-9),
            "projection left the set (trial {trial})"
        );
        for _ in 0..20 {
            let z = feasible(set, &mut r, kappa, by_state);
            assert!(set.contains(&z, 1e-9));
            let vi: f64 = (0..n).map(|k| (y[k] - x[k]) * (z[k] - x[k])).sum();
            assert!(
                vi <= 1e-9,
                "variational inequality violated: {vi:e} (trial {trial})"
            );
        }
        // Projecting a feasible point leaves it where it is.
        let z = feasible(set, &mut r, kappa, by_state);
        let mut zz = z.clone();
        set.project(&mut zz);
        assert!(rel_err(&zz, &z) < 1e-12);
    }
}

#[test]
fn s_rect_l2_projection_is_feasible_and_optimal() {
    for (seed, kappa) in [(1, 0.01), (2, 0.1), (3, 0.5)] {
        let mdp = random_mdp(seed, 6, 3, 0.9);
        let set =
            L2Ball::s_rect(mdp.kernel(), &Radius::Scalar(kappa), Support::Nominal, 0.0).unwrap();
        check(&set, kappa, true, seed + 100);
    }
}

#[test]
fn sa_rect_l2_projection_is_feasible_and_optimal() {
    let mdp = random_mdp(4, 5, 2, 0.9);
    let set = L2Ball::sa_rect(mdp.kernel(), &Radius::Scalar(0.05), Support::Nominal, 0.0).unwrap();
    check(&set, 0.05, false, 7);
}

#[test]
fn radius_zero_projects_to_the_nominal_kernel() {
    let mdp = random_mdp(5, 4, 2, 0.9);
    let set = L2Ball::s_rect(mdp.kernel(), &Radius::Scalar(0.0), Support::Nominal, 0.0).unwrap();
    let mut y: Vec<f64> = mdp.kernel().values().iter().map(|v| v + 0.2).collect();
    set.project(&mut y);
    assert!(rel_err(&y, mdp.kernel().values()) < 1e-15);
}

#[test]
fn invalid_settings_name_the_place() {
    let mdp = random_mdp(6, 3, 2, 0.9);
    let e = L2Ball::s_rect(
        mdp.kernel(),
        &Radius::PerBlock(vec![0.1, -0.2, 0.1]),
        Support::Nominal,
        0.0,
    )
    .unwrap_err();
    assert!(matches!(e, AmbiguityError::Radius { .. }));
    assert_eq!(
        e.to_string(),
        "s-rect-l2: radius -0.2 for state 1 is negative or not finite"
    );
    let e = L2Ball::s_rect(
        mdp.kernel(),
        &Radius::PerBlock(vec![0.1]),
        Support::Nominal,
        0.0,
    )
    .unwrap_err();
    assert_eq!(
        e.to_string(),
        "s-rect-l2: 3 radii needed (one per state), got 1"
    );
    let e = L2Ball::sa_rect(mdp.kernel(), &Radius::Scalar(0.1), Support::Nominal, 0.5).unwrap_err();
    assert!(
        e.to_string()
            .contains("floor 0.5 on row (s=0, a=0) with 3 next states leaves no kernel"),
        "{e}"
    );
}
