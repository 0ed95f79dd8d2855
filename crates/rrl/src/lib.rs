//! rrl: robust reinforcement learning with general utility.
//!
//! `min_θ max_{ξ∈Ξ} f(λ_{θ,ξ})`: an agent picks a policy, nature picks a transition kernel from
//! an ambiguity set around a nominal model, and the agent minimizes a utility of the discounted
//! state-action occupancy under the worst kernel. See `SPEC.md` for the mathematics.
//!
//! Modules, bottom to top: [`model`] and [`utility`]; [`policy`], [`kernel`], [`ambiguity`];
//! [`eval`] (exact occupancy and Theorem-1 gradients); [`sample`] (trajectory estimators);
//! [`robust`] (robust Bellman operators, robust policy evaluation); [`certify`] (conic lower
//! bounds, certificates); [`solve`] (the driver loop and the algorithms); [`problem`] (the typed whole-problem API:
//! spec → built objects → report); [`io`] (problem files and result JSON, on top).

// Numeric kernels index several arrays in step; explicit ranges read clearer there.
#![allow(clippy::needless_range_loop)]

pub mod ambiguity;
pub mod bench;
pub mod certify;
pub mod eval;
pub mod io;
pub mod kernel;
pub mod model;
pub mod policy;
pub mod preset;
pub mod problem;
pub mod robust;
pub mod sample;
pub mod solve;
pub mod utility;

/// The crate version, recorded in results.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
