//! Model generators: Garnet and the paper's Appendix-A nominal kernel.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use super::{Mdp, MdpBuilder, Sense};

/// The nominal kernel of the paper's experiment (SPEC §7), drawn with NumPy's `RandomState(1)`
/// and shipped as a CRAAM file so that results are comparable across implementations.
pub const PAPER_APPENDIX_A_CSV: &str =
    include_str!("../../data/paper-appendix-a-nominal-kernel.csv");

/// The paper's Appendix-A model: 10 states, 5 actions, γ = 0.95, uniform ρ, zero costs, with
/// the shipped nominal kernel.
pub fn paper_appendix_a() -> Mdp {
    let mdp = super::craam::parse(PAPER_APPENDIX_A_CSV, 0.95).expect("the shipped kernel is valid");
    debug_assert_eq!((mdp.n_states(), mdp.n_actions()), (10, 5));
    mdp
}

/// A model drawn like the paper's (`ξ⁰(s,a,·) ∝ |10 + N(0,1)|` per entry) from rrl's own
/// generator with the given seed; other sizes allowed.
pub fn paper_like(n_states: usize, n_actions: usize, gamma: f64, seed: u64) -> Mdp {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut b = MdpBuilder::new(n_states, n_actions, Sense::Cost).gamma(gamma);
    for s in 0..n_states {
        for a in 0..n_actions {
            let w: Vec<f64> = (0..n_states)
                .map(|_| {
                    let z: f64 = StandardNormal.sample(&mut rng);
                    (10.0 + z).abs()
                })
                .collect();
            let total: f64 = w.iter().sum();
            for (t, x) in w.iter().enumerate() {
                b.add_transition(s, a, t, x / total);
            }
            b.set_cost(s, a, 0.0);
        }
    }
    b.build().expect("generated rows are valid")
}

/// A Garnet MDP: every `(s, a)` row has `branching` distinct next states chosen uniformly, with
/// probabilities from uniform weights; cost `c(s, a) ~ U[0, 1)`. Cost sense, uniform ρ.
///
/// Panics where [`try_garnet`] returns an error (sizes out of range); for sizes from input use
/// that.
pub fn garnet(n_states: usize, n_actions: usize, branching: usize, gamma: f64, seed: u64) -> Mdp {
    try_garnet(n_states, n_actions, branching, gamma, seed, Sense::Cost)
        .expect("garnet sizes within range")
}

/// [`garnet`] with the drawn numbers read in `sense` (costs or rewards), or an error for sizes
/// out of range (`1 ≤ branching ≤ states`, [`super::limits`]) checked before anything is
/// allocated.
pub fn try_garnet(
    n_states: usize,
    n_actions: usize,
    branching: usize,
    gamma: f64,
    seed: u64,
    sense: Sense,
) -> Result<Mdp, super::ModelError> {
    if n_states == 0 {
        return Err(super::ModelError::NoStates);
    }
    if n_actions == 0 {
        return Err(super::ModelError::NoActions);
    }
    if branching == 0 || branching > n_states {
        return Err(super::ModelError::Dimension {
            what: "garnet branching (1 ≤ branching ≤ states)",
            expected: n_states,
            got: branching,
        });
    }
    super::check_gamma(gamma)?;
    let transitions = (n_states as u64)
        .saturating_mul(n_actions as u64)
        .saturating_mul(branching as u64);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut b = MdpBuilder::with_capacity(n_states, n_actions, sense, transitions)?.gamma(gamma);
    let mut chosen = Vec::with_capacity(branching);
    for s in 0..n_states {
        for a in 0..n_actions {
            chosen.clear();
            if branching == n_states {
                chosen.extend(0..n_states);
            } else {
                while chosen.len() < branching {
                    let t = (uniform(&mut rng) * n_states as f64) as usize;
                    if !chosen.contains(&t) {
                        chosen.push(t);
                    }
                }
            }
            let w: Vec<f64> = (0..branching).map(|_| 1.0 - uniform(&mut rng)).collect();
            let total: f64 = w.iter().sum();
            for (&t, x) in chosen.iter().zip(&w) {
                b.add_transition(s, a, t, x / total);
            }
            b.set_cost(s, a, uniform(&mut rng));
        }
    }
    b.build()
}

/// A uniform draw in [0, 1) with 53 random bits (rand's standard `f64`: the top 53 bits of
/// one 64-bit word, times 2⁻⁵³).
pub(crate) fn uniform<R: Rng>(rng: &mut R) -> f64 {
    rand::RngExt::random::<f64>(rng)
}
