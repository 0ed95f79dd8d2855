//! Ambiguity sets around a nominal kernel (SPEC §3): projection, membership, and (for
//! polyhedral sets) worst-case oracles.

pub mod l2;
pub mod simplex;

use std::sync::Arc;

pub use l2::L2Ball;

use crate::model::{Kernel, Pattern};

/// Which next states nature may use (SPEC §3).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Support {
    /// Any next state.
    #[default]
    Full,
    /// Only the next states listed for `(s, a)` in the model.
    Nominal,
}

/// A radius: one number, one per state (s-rectangular) or one per pair (sa-rectangular).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(untagged)]
pub enum Radius {
    Scalar(f64),
    PerBlock(Vec<f64>),
}

/// An invalid ambiguity-set setting, naming where it fails.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AmbiguityError {
    #[error("{set}: radius {value} for {place} is negative or not finite")]
    Radius {
        set: &'static str,
        place: String,
        value: f64,
    },
    #[error("{set}: {expected} radii needed (one per {per}), got {got}")]
    RadiusCount {
        set: &'static str,
        per: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("{set}: floor {floor} on row (s={state}, a={action}) with {entries} next states leaves no kernel (floor × entries > 1)")]
    Floor {
        set: &'static str,
        state: usize,
        action: usize,
        floor: f64,
        entries: usize,
    },
    #[error("{set}: the nominal row (s={state}, a={action}) has an entry {value} below the floor {floor}, so the nominal kernel lies outside its own set")]
    NominalOutside {
        set: &'static str,
        state: usize,
        action: usize,
        value: f64,
        floor: f64,
    },
}

/// A set `Ξ` of kernels over a fixed pattern (the support rule decides which).
pub trait AmbiguitySet: Send + Sync {
    fn name(&self) -> &'static str;
    /// The nominal kernel `ξ⁰`, on the set's pattern.
    fn nominal(&self) -> &Kernel;
    fn pattern(&self) -> &Arc<Pattern> {
        self.nominal().pattern()
    }
    /// Euclidean projection of kernel values (over the pattern) onto the set, in place.
    fn project(&self, xi: &mut [f64]);
    /// Whether `xi` lies in the set up to `tol`.
    fn contains(&self, xi: &[f64], tol: f64) -> bool;
}

/// The nominal kernel on the pattern the support rule allows.
pub fn nominal_on_support(nominal: &Kernel, support: Support) -> Kernel {
    match support {
        Support::Nominal => nominal.clone(),
        Support::Full => {
            let p = nominal.pattern();
            nominal.on_pattern(Arc::new(Pattern::dense(p.n_states(), p.n_actions())))
        }
    }
}

/// `ξ = ξ⁰`: no ambiguity.
#[derive(Clone, Debug)]
pub struct NoAmbiguity {
    nominal: Kernel,
}

impl NoAmbiguity {
    pub fn new(nominal: Kernel) -> Self {
        NoAmbiguity { nominal }
    }
}

impl AmbiguitySet for NoAmbiguity {
    fn name(&self) -> &'static str {
        "none"
    }
    fn nominal(&self) -> &Kernel {
        &self.nominal
    }
    fn project(&self, xi: &mut [f64]) {
        xi.copy_from_slice(self.nominal.values());
    }
    fn contains(&self, xi: &[f64], tol: f64) -> bool {
        xi.iter()
            .zip(self.nominal.values())
            .all(|(a, b)| (a - b).abs() <= tol)
    }
}

/// Checks a floor against every row of the pattern and the nominal kernel.
pub(crate) fn check_floor(
    set: &'static str,
    nominal: &Kernel,
    floor: f64,
) -> Result<(), AmbiguityError> {
    let p = nominal.pattern();
    for s in 0..p.n_states() {
        for a in 0..p.n_actions() {
            let r = p.row(s, a);
            if floor * r.len() as f64 > 1.0 + 1e-12 {
                return Err(AmbiguityError::Floor {
                    set,
                    state: s,
                    action: a,
                    floor,
                    entries: r.len(),
                });
            }
            if let Some(&value) = nominal.values()[r].iter().find(|&&v| v < floor - 1e-12) {
                return Err(AmbiguityError::NominalOutside {
                    set,
                    state: s,
                    action: a,
                    value,
                    floor,
                });
            }
        }
    }
    Ok(())
}

/// Resolves a radius into one value per block (state or pair), validating it.
pub(crate) fn resolve_radius(
    set: &'static str,
    radius: &Radius,
    blocks: usize,
    per: &'static str,
    n_actions: usize,
) -> Result<Vec<f64>, AmbiguityError> {
    let r = match radius {
        Radius::Scalar(v) => vec![*v; blocks],
        Radius::PerBlock(v) if v.len() == blocks => v.clone(),
        Radius::PerBlock(v) => {
            return Err(AmbiguityError::RadiusCount {
                set,
                per,
                expected: blocks,
                got: v.len(),
            })
        }
    };
    for (i, &value) in r.iter().enumerate() {
        if !(value.is_finite() && value >= 0.0) {
            let place = if per == "state" {
                format!("state {i}")
            } else {
                format!("(s={}, a={})", i / n_actions, i % n_actions)
            };
            return Err(AmbiguityError::Radius { set, place, value });
        }
    }
    Ok(r)
}

impl AmbiguitySet for MixtureSimplexSet {
    fn name(&self) -> &'static str {
        "mixture-simplex"
    }
    fn nominal(&self) -> &Kernel {
        &self.nominal
    }
    fn project(&self, xi: &mut [f64]) {
        simplex::project(xi);
    }
    fn contains(&self, xi: &[f64], tol: f64) -> bool {
        xi.iter().all(|&x| x >= -tol) && (xi.iter().sum::<f64>() - 1.0).abs() <= tol
    }
}

/// The weights simplex of a mixture kernel, seen as a set (its `nominal` is the kernel of the
/// starting weights).
#[derive(Clone, Debug)]
pub struct MixtureSimplexSet {
    pub nominal: Kernel,
}
