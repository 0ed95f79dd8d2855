//! What a run returns: a typed [`Report`] that result files, the CLI and the Python bindings
//! read.

use serde::{Deserialize, Serialize};

use super::spec::Algorithm;
use crate::model::Kernel;
use crate::robust::RobustEvalSettings;
use crate::solve::Status;

/// Which kind of run made a report.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Command {
    /// A solve: the returned policy and its worst case.
    Solve,
    /// The robust evaluation of a given policy.
    Evaluate,
    /// The evaluation of a given policy with a certificate.
    Certify,
}

/// What the objective and the bounds measure.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ObjectiveSense {
    /// Rewards (a linear utility on a reward model): larger is better, the worst case is a
    /// lower bound on what the policy earns.
    Reward,
    /// Costs or `f(λ)` as minimized.
    Cost,
    /// A constraint's robust value (no feasible start was found).
    Constraint,
}

/// A certificate: a lower bound on the robust optimum and the gap to the policy's worst case
/// (SPEC §9).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Certificate {
    /// The lower bound, in the report's sense.
    pub lower_bound: f64,
    /// `worst case − lower bound` in the minimized sense (≥ 0).
    pub gap: f64,
}

/// The settings a run used besides the problem.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Settings {
    /// A solver's settings.
    Solver(Algorithm),
    /// A robust evaluation's settings (successive linearization).
    Evaluation(RobustEvalSettings),
    /// None besides the problem (exact evaluation, or no solver ran).
    None,
}

/// What a solve, an evaluation or a certificate found.
#[derive(Clone, Debug)]
pub struct Report {
    /// The kind of run.
    pub command: Command,
    /// Converged, finished, stalled, failed, ... (see [`Status`]).
    pub status: Status,
    /// One line for people: what ran and how it ended.
    pub message: String,
    /// The algorithm (`"ppi"`, `"algorithm1"`, `"robust-policy-evaluation"`, ...).
    pub algorithm: String,
    /// The objective the solver reports: for a linear utility `ρᵀv` in the model's sense;
    /// otherwise `f(λ)` as minimized.
    pub objective: f64,
    /// What the objective measures.
    pub objective_sense: ObjectiveSense,
    /// The worst case `Φ(π) = max_ξ f(λ_{π,ξ})` of the policy (an upper bound on the robust
    /// optimum; for rewards the worst-case reward).
    pub worst_case: f64,
    /// A lower bound and the gap, when certified.
    pub certificate: Option<Certificate>,
    /// `π[s·A + a]`.
    pub policy: Vec<f64>,
    /// The worst-case kernel for the policy, on the set's pattern.
    pub kernel: Kernel,
    /// Robust values `v[s]` in the model's sense (linear and entropy-regularized utilities).
    pub values: Option<Vec<f64>>,
    /// `λ[s·A + a]` under the worst-case kernel, in the problem's convention.
    pub occupancy: Vec<f64>,
    /// Iterations the solver ran.
    pub iterations: usize,
    /// Transitions sampled.
    pub samples: u64,
    /// Seconds the solver ran.
    pub seconds: f64,
    /// The seed of the random streams, where one was used.
    pub seed: Option<u64>,
    /// The settings used besides the problem.
    pub settings: Settings,
    /// What `kernel` is nature's response to, when robust policy evaluation gave it (linear
    /// utility): a certificate lets the kernel go while it bounds others, and builds it again.
    pub(crate) kernel_response: Option<KernelResponse>,
}

/// The values a report's kernel is nature's response to, for the report's policy and the
/// problem's linear costs, with a fingerprint of the kernel and policy they were found for
/// (a report whose kernel or policy was changed since holds its kernel instead).
#[derive(Clone, Debug)]
pub(crate) struct KernelResponse {
    pub nature: crate::robust::Nature,
    pub values: Vec<f64>,
    pub fingerprint: u64,
}

/// A hash of the bits of a kernel's values and a policy (FNV-1a over 64-bit words).
pub(crate) fn fingerprint(kernel: &Kernel, policy: &[f64]) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for x in kernel.values().iter().chain(policy) {
        h = (h ^ x.to_bits()).wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}
