#![allow(dead_code)]
//! Seeded random instances shared by the integration tests.

pub mod conic;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use rrl::ambiguity::{build, Support};
use rrl::model::{Mdp, Sense};
use rrl::robust::{Nature, RobustMdp};
use rrl::solve::robust_dp::{solve, DpMethod, DpResult, DpSettings};
use rrl::solve::Status;

/// Every robust DP method.
pub const METHODS: [DpMethod; 4] = [
    DpMethod::ValueIteration,
    DpMethod::GaussSeidel,
    DpMethod::ModifiedPolicyIteration,
    DpMethod::PartialPolicyIteration,
];

/// A robust DP solve to 1e-9 with a scalar radius; it must converge.
pub fn run(
    mdp: &Mdp,
    set: &str,
    radius: f64,
    support: Support,
    nature: Nature,
    m: DpMethod,
) -> DpResult {
    let set = build(
        set,
        mdp.kernel(),
        &rrl::ambiguity::Radius::Scalar(radius),
        support,
        0.0,
    )
    .unwrap();
    let settings = DpSettings {
        method: m,
        nature,
        tolerance: 1e-9,
        ..DpSettings::default()
    };
    let r = solve(RobustMdp::new(mdp, set.as_ref(), nature), settings).unwrap();
    assert_eq!(r.status, Status::Converged, "{}", r.message);
    r
}

pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

pub fn unif(r: &mut ChaCha8Rng) -> f64 {
    (r.next_u64() >> 11) as f64 / (1u64 << 53) as f64
}

/// A random distribution with every entry at least `min_share / n`.
pub fn distribution(r: &mut ChaCha8Rng, n: usize) -> Vec<f64> {
    let w: Vec<f64> = (0..n).map(|_| 0.2 + unif(r)).collect();
    let t: f64 = w.iter().sum();
    w.into_iter().map(|x| x / t).collect()
}

/// A dense random MDP with ρ > 0.
pub fn random_mdp(seed: u64, ns: usize, na: usize, gamma: f64) -> Mdp {
    let mut r = rng(seed);
    let mut p = Vec::new();
    for _ in 0..ns * na {
        p.extend(distribution(&mut r, ns));
    }
    let c: Vec<f64> = (0..ns * na).map(|_| unif(&mut r)).collect();
    let rho = distribution(&mut r, ns);
    Mdp::from_dense(ns, na, gamma, rho, &p, &c, Sense::Cost).unwrap()
}

/// A random interior policy.
pub fn random_policy(seed: u64, ns: usize, na: usize) -> Vec<f64> {
    let mut r = rng(seed);
    (0..ns).flat_map(|_| distribution(&mut r, na)).collect()
}

pub fn rel_err(a: &[f64], b: &[f64]) -> f64 {
    let num: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).powi(2))
        .sum::<f64>()
        .sqrt();
    let den: f64 = b.iter().map(|y| y * y).sum::<f64>().sqrt();
    num / den.max(1e-300)
}

/// The largest entry-wise difference.
pub fn max_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}
