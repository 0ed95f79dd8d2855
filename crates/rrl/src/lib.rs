//! rrl: robust reinforcement learning with general utility.
//!
//! `min_θ max_{ξ∈Ξ} f(λ_{θ,ξ})`: an agent picks a policy, nature picks a transition kernel from
//! an ambiguity set around a nominal model, and the agent minimizes a utility of the discounted
//! state-action occupancy under the worst kernel. See `SPEC.md` for the mathematics.
//!
//! The common path is [`problem`]: a typed [`ProblemSpec`] (built in code, or read from a
//! problem file by [`io::problem`]) is built into the solvers' objects and run to a typed
//! [`Report`]; [`prelude`] imports what it needs.
//!
//! Modules, bottom to top: [`model`] (models and their file formats) and [`utility`];
//! [`policy`], [`kernel`], [`ambiguity`]; [`eval`] (exact occupancy and Theorem-1 gradients);
//! [`sample`] (trajectory estimators); [`robust`] (robust Bellman operators, robust policy
//! evaluation); [`certify`] (conic lower bounds, certificates); [`solve`] (the driver loop and
//! the algorithms); [`preset`] and [`bench`](mod@bench) (built-in experiments); [`problem`] (the typed
//! whole-problem API: spec → built objects → report); [`io`] (problem files and result JSON,
//! on top).
//!
//! # Robust DP on a CRAAM file
//!
//! ```
//! use rrl::prelude::*;
//!
//! let chain = concat!(env!("CARGO_MANIFEST_DIR"), "/../../examples/data/chain.csv");
//! let spec = ProblemSpec::new(Source::Craam { path: chain.into() })
//!     .with_gamma(0.9)
//!     .with_ambiguity(SetKind::SaRectL1, 0.1)
//!     .with_algorithm(AlgorithmName::Ppi.default_settings());
//! let built = spec.build()?;
//! let report = solve(&built, &mut [], Limits::default())?;
//! assert_eq!(report.status, Status::Converged);
//! // The worst case of the returned policy is its robust value, within the tolerance.
//! assert!((report.worst_case - report.objective).abs() < 1e-6);
//! println!("robust values {:?}", report.values);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
//! # Algorithm 1 on the paper's preset
//!
//! ```
//! use rrl::prelude::*;
//! use rrl::preset::PaperAppendixA;
//! use rrl::solve::{run, Algorithm1};
//!
//! let preset = PaperAppendixA::new().quick();
//! let alg = Algorithm1::new(
//!     &preset.problem,
//!     &preset.set,
//!     preset.settings.clone(),
//!     preset.theta0.clone(),
//!     preset.xi0.clone(),
//! )?;
//! let mut history = History::default();
//! let result = run(alg, &mut [&mut history], Limits::default())?;
//! assert_eq!(result.status, Status::Finished);
//! let start = &history.0[0];
//! println!(
//!     "gradient-mapping norm {:.3e} -> {:.3e} with {} samples",
//!     start.grad_map_total(),
//!     result.grad_map_total(),
//!     result.samples
//! );
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
//! # Algorithm 2 with a certificate
//!
//! ```
//! use rrl::prelude::*;
//! use rrl::solve::algorithm2::Algorithm2Settings;
//!
//! let spec = ProblemSpec::new(Source::Garnet { states: 6, actions: 3, branching: Some(3), seed: 11 })
//!     .with_gamma(0.9)
//!     .with_ambiguity(SetKind::SRectL1, 0.2)
//!     .with_utility(UtilityKind::StateEntropy {}, OccupancyMode::Normalized)
//!     .with_algorithm(Algorithm::Algorithm2(Algorithm2Settings { k: 50, ..Default::default() }));
//! let built = spec.build()?;
//! let mut report = solve(&built, &mut [], Limits::default())?;
//! certify(&built, &mut report)?;
//! let c = report.certificate.expect("certified");
//! // The policy's worst case lies above the bound on the robust optimum.
//! assert!(c.lower_bound <= report.worst_case + 1e-9 && c.gap >= 0.0);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
//! # A utility of your own
//!
//! Implement [`utility::Utility`] (its value and gradient, the pseudo-cost) and put it in
//! place of the specification's; the general-utility solvers take it as it is.
//!
//! ```
//! use std::sync::Arc;
//! use rrl::prelude::*;
//! use rrl::utility::{Shape, Utility, UtilityError};
//!
//! /// `f(λ) = ½ Σ λ(s, a)²`: spreads the occupancy over every pair.
//! struct Spread;
//!
//! impl Utility for Spread {
//!     fn name(&self) -> &'static str {
//!         "spread"
//!     }
//!     fn value(&self, _: Shape, lambda: &[f64]) -> Result<f64, UtilityError> {
//!         Ok(0.5 * lambda.iter().map(|l| l * l).sum::<f64>())
//!     }
//!     fn pseudo_cost(&self, _: Shape, lambda: &[f64], out: &mut [f64]) -> Result<(), UtilityError> {
//!         out.copy_from_slice(lambda);
//!         Ok(())
//!     }
//!     fn is_convex(&self) -> bool {
//!         true
//!     }
//! }
//!
//! let mut settings = rrl::solve::algorithm1::Algorithm1Settings::default();
//! settings.mode = rrl::solve::algorithm1::GradientMode::Exact;
//! (settings.k, settings.k2) = (5, 5);
//! let spec = ProblemSpec::new(Source::RiverSwim { states: 6 })
//!     .with_gamma(0.9)
//!     .with_ambiguity(SetKind::SaRectL1, 0.05)
//!     .with_algorithm(Algorithm::Algorithm1(settings));
//! let mut built = spec.build()?;
//! built.utility = Arc::new(Spread);
//! let report = solve(&built, &mut [], Limits::default())?;
//! assert!(report.objective.is_finite());
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

// Numeric kernels index several arrays in step; explicit ranges read clearer there.
#![allow(clippy::needless_range_loop)]
#![warn(missing_docs)]

pub mod ambiguity;
pub mod bench;
pub mod certify;
mod duo;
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

/// What the common path needs: the problem API, its file format and the run settings.
pub mod prelude {
    pub use crate::eval::OccupancyMode;
    pub use crate::io::problem::{from_toml, load, to_toml};
    pub use crate::problem::{
        certify, evaluate, solve, Algorithm, AlgorithmName, Built, History, Limits, Observer,
        ProblemSpec, Report, SetKind, Source, Status, UtilityKind,
    };
}

pub use problem::{ProblemSpec, Report};
