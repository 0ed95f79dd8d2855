//! The typed problem specification: what a problem file says, as Rust values.
//!
//! A [`ProblemSpec`] names a model source, an ambiguity set, a utility, a policy class and a
//! solver with its own settings. Every choice with its own keys is an enum whose variants
//! carry exactly those keys, so a key meant for another variant is an error, and the names a
//! user may write (and their lists in error messages and `--help`) come from the enums.
//!
//! In code, build the values directly (every field is public) or start from
//! [`ProblemSpec::new`] and its `with_*` methods; problem files are read and written by
//! [`crate::io::problem`]. [`ProblemSpec::build`] checks the values against the model and
//! builds the objects the solvers use.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

pub use crate::ambiguity::SetKind;
use crate::ambiguity::{Radius, Support};
use crate::eval::OccupancyMode;
use crate::model::Sense;
use crate::solve::algorithm1::Algorithm1Settings;
use crate::solve::algorithm2::{Algorithm2Settings, DoubleLoopSettings};
use crate::solve::robust_dp::DpSettings;
use crate::utility::ConstraintForm;

/// A whole problem: model, ambiguity set, utility, policy class and solver.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProblemSpec {
    /// Where the nominal model comes from (`[mdp]`).
    pub mdp: ModelSpec,
    /// Nature's ambiguity set around the nominal kernel (`[ambiguity]`; default: none).
    #[serde(default)]
    pub ambiguity: AmbiguitySpec,
    /// The utility of the occupancy measure (`[utility]`; default: the model's own linear
    /// cost).
    #[serde(default)]
    pub utility: UtilitySpec,
    /// The policy class (`[policy]`; default: direct).
    #[serde(default)]
    pub policy: PolicySpec,
    /// The solver and its settings (`[solver]`; default: by the utility).
    #[serde(default)]
    pub solver: SolverSpec,
    /// The problem file this came from, if any: errors name it, and relative paths (model
    /// files, a start policy) are read from its folder (from the working directory when
    /// `None`).
    #[serde(skip)]
    pub file: Option<PathBuf>,
    /// The problem file's text, if it came from one: errors found when the problem is built
    /// get the line and column of their key from it.
    #[serde(skip)]
    pub text: SourceText,
}

/// The text a problem was read from (for locating errors found later); it takes no part in
/// comparisons: two problems are equal when their settings are.
#[derive(Clone, Debug, Default)]
pub struct SourceText(pub Option<std::sync::Arc<str>>);

impl SourceText {
    /// The text, if any.
    pub fn as_deref(&self) -> Option<&str> {
        self.0.as_deref()
    }
}

impl PartialEq for SourceText {
    fn eq(&self, _: &Self) -> bool {
        true
    }
}

impl ProblemSpec {
    /// A problem on `source` with every other section at its default (no ambiguity, the
    /// model's linear cost, direct policies, the default solver).
    pub fn new(source: Source) -> Self {
        ProblemSpec {
            mdp: ModelSpec {
                source,
                gamma: None,
                sense: None,
                initial: None,
            },
            ambiguity: AmbiguitySpec::default(),
            utility: UtilitySpec::default(),
            policy: PolicySpec::default(),
            solver: SolverSpec::default(),
            file: None,
            text: SourceText::default(),
        }
    }

    /// Sets the discount factor `γ`.
    pub fn with_gamma(mut self, gamma: f64) -> Self {
        self.mdp.gamma = Some(gamma);
        self
    }

    /// Sets the ambiguity set: `set` with radius `radius` (support and floor at their
    /// defaults).
    pub fn with_ambiguity(mut self, set: SetKind, radius: f64) -> Self {
        self.ambiguity = AmbiguitySpec {
            set,
            radius: Radius::Scalar(radius),
            ..AmbiguitySpec::default()
        };
        self
    }

    /// Sets the utility.
    pub fn with_utility(mut self, kind: UtilityKind, occupancy: OccupancyMode) -> Self {
        self.utility = UtilitySpec { occupancy, kind };
        self
    }

    /// Sets the policy class.
    pub fn with_policy(mut self, parameterization: Parameterization) -> Self {
        self.policy.parameterization = parameterization;
        self
    }

    /// Sets the algorithm and its settings.
    pub fn with_algorithm(mut self, algorithm: Algorithm) -> Self {
        self.solver.algorithm = Some(algorithm);
        self
    }

    /// Sets the seed of the solver's random streams.
    pub fn with_seed(mut self, seed: u64) -> Self {
        self.solver.seed = Some(seed);
        self
    }

    /// The algorithm that runs: the one named, or robust DP (`ppi`) for a linear utility and
    /// Algorithm 1 otherwise, each with its default settings.
    pub fn algorithm(&self) -> Algorithm {
        self.solver.algorithm.clone().unwrap_or_else(|| {
            if self.utility.kind.is_linear() {
                AlgorithmName::Ppi.default_settings()
            } else {
                AlgorithmName::Algorithm1.default_settings()
            }
        })
    }
}

/// `[mdp]`: a model source with the keys every source shares.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSpec {
    /// The source and its own keys.
    pub source: Source,
    /// Discount factor `γ ∈ [0, 1)`: required where the source carries none (CRAAM, NumPy,
    /// generated models), otherwise it replaces the source's own.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gamma: Option<f64>,
    /// The model's sense: a Garnet model may be read as rewards; other sources have a fixed
    /// sense, which this may only repeat.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sense: Option<Sense>,
    /// The initial distribution `ρ` (default: the source's own, uniform for most).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub initial: Option<Initial>,
}

/// `initial = "uniform"`, a state index, or a list of probabilities.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(untagged)]
pub enum Initial {
    /// `"uniform"`.
    Name(String),
    /// All mass on one state.
    Index(usize),
    /// `ρ(s)` for every state.
    List(Vec<f64>),
}

/// A FrozenLake map: `"4x4"`, `"8x8"` or rows of `S`/`F`/`H`/`G`.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(untagged)]
pub enum MapSpec {
    /// `"4x4"` or `"8x8"`, the maps of gymnasium.
    Name(String),
    /// The rows of a custom map.
    Rows(Vec<String>),
}

impl Default for MapSpec {
    fn default() -> Self {
        MapSpec::Name("4x4".into())
    }
}

fn six() -> usize {
    6
}
fn ten() -> usize {
    10
}
fn three() -> usize {
    3
}
fn yes() -> bool {
    true
}
fn inventory_defaults() -> crate::model::domains::Inventory {
    crate::model::domains::Inventory::default()
}
fn capacity() -> usize {
    inventory_defaults().capacity
}
fn max_demand() -> usize {
    inventory_defaults().max_demand
}
fn price() -> f64 {
    inventory_defaults().price
}
fn unit_cost() -> f64 {
    inventory_defaults().unit_cost
}
fn fixed_cost() -> f64 {
    inventory_defaults().fixed_cost
}
fn holding_cost() -> f64 {
    inventory_defaults().holding_cost
}

/// `[mdp] source`: where the nominal model comes from, with the keys of that source only.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub enum Source {
    /// A CRAAM CSV file (`idstatefrom,idaction,idstateto,probability,reward`), reward sense.
    Craam {
        /// The file, relative to the problem file.
        path: PathBuf,
    },
    /// A folder with `P.npy` and `c.npy` (cost) or `r.npy` (reward), optionally `rho.npy`.
    Npy {
        /// The folder, relative to the problem file.
        path: PathBuf,
    },
    /// rrl's JSON model format (docs/model-format.md).
    Json {
        /// The file, relative to the problem file.
        path: PathBuf,
    },
    /// A seeded Garnet model (cost sense unless `sense = "reward"`).
    Garnet {
        /// States (default 10).
        #[serde(default = "ten")]
        states: usize,
        /// Actions (default 3).
        #[serde(default = "three")]
        actions: usize,
        /// Next states per pair (default `min(states, 3)`).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        branching: Option<usize>,
        /// Generator seed (default 0).
        #[serde(default)]
        seed: u64,
    },
    /// RiverSwim (reward sense).
    RiverSwim {
        /// States (default 6).
        #[serde(default = "six")]
        states: usize,
    },
    /// The machine-replacement model of Delage and Mannor (reward sense).
    MachineReplacement {},
    /// The 5×5 grid world (reward sense; γ defaults to 0.9).
    GridWorld {},
    /// FrozenLake as in gymnasium (reward sense).
    FrozenLake {
        /// The map (default `"4x4"`).
        #[serde(default)]
        map: MapSpec,
        /// Slippery moves (default true).
        #[serde(default = "yes")]
        slippery: bool,
    },
    /// A single-item inventory (reward sense).
    Inventory {
        /// Largest stock (default 10).
        #[serde(default = "capacity")]
        capacity: usize,
        /// Demand is uniform on `0..=max_demand` (default 4).
        #[serde(default = "max_demand")]
        max_demand: usize,
        /// Revenue per unit sold (default 2).
        #[serde(default = "price")]
        price: f64,
        /// Cost per unit ordered (default 1).
        #[serde(default = "unit_cost")]
        unit_cost: f64,
        /// Cost of a non-empty order (default 0.5).
        #[serde(default = "fixed_cost")]
        fixed_cost: f64,
        /// Cost per unit held (default 0.1).
        #[serde(default = "holding_cost")]
        holding_cost: f64,
    },
    /// The paper's Appendix-A model (cost sense; γ defaults to 0.95).
    PaperAppendixA {},
}

/// `[ambiguity]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AmbiguitySpec {
    /// The family.
    pub set: SetKind,
    /// One radius, or one per state (s-rectangular) or per pair (sa-rectangular).
    pub radius: Radius,
    /// Which next states nature may use.
    pub support: Support,
    /// A floor on every kernel entry nature may move.
    pub floor: f64,
}

impl Default for AmbiguitySpec {
    fn default() -> Self {
        AmbiguitySpec {
            set: SetKind::None,
            radius: Radius::Scalar(0.0),
            support: Support::Full,
            floor: 0.0,
        }
    }
}

/// `[utility]`: the utility and the occupancy convention it reads.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UtilitySpec {
    /// Total mass of the occupancy measure: `1/(1−γ)` or 1.
    pub occupancy: OccupancyMode,
    /// The utility and its own keys.
    pub kind: UtilityKind,
}

impl Default for UtilitySpec {
    fn default() -> Self {
        UtilitySpec {
            occupancy: OccupancyMode::Unnormalized,
            kind: UtilityKind::Linear { cost: None },
        }
    }
}

/// Costs `c[s][a]` in the model's sense.
pub type Table2 = Vec<Vec<f64>>;

fn one() -> f64 {
    1.0
}
fn tenth() -> f64 {
    0.1
}

/// `[utility] kind`: the utility of the occupancy measure, with its own keys.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub enum UtilityKind {
    /// `⟨c, λ⟩`: plain or robust MDPs.
    Linear {
        /// `c[s][a]` in the model's sense (default: the model's own costs or rewards).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        cost: Option<Table2>,
    },
    /// Entropy of the state occupancy (pure exploration), minimized as `Σ d log d`.
    StateEntropy {},
    /// Entropy of the state-action occupancy.
    StateActionEntropy {},
    /// KL divergence to an expert's occupancy (imitation).
    KlImitation {
        /// `π_E[s][a]`; its occupancy under the nominal kernel is the target.
        expert_policy: Table2,
    },
    /// Squared distance to an expert's occupancy.
    Distance {
        /// `π_E[s][a]`; its occupancy under the nominal kernel is the target.
        expert_policy: Table2,
    },
    /// A linear cost with constraints `⟨c_i, λ⟩ ≤ τ_i` as a barrier or a penalty.
    Constrained {
        /// The objective's `c[s][a]` (default: the model's own).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        cost: Option<Table2>,
        /// The constraints.
        constraints: Vec<ConstraintSpec>,
        /// Barrier or penalty (default: log barrier).
        #[serde(default = "log_barrier")]
        form: ConstraintForm,
        /// Its weight `μ > 0` (default 1).
        #[serde(default = "one")]
        mu: f64,
    },
    /// A linear cost plus `μ` times the negative policy entropy.
    EntropyRegularized {
        /// `c[s][a]` (default: the model's own).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        cost: Option<Table2>,
        /// The regularization weight `μ > 0` (default 0.1).
        #[serde(default = "tenth")]
        mu: f64,
    },
    /// A weighted sum of utilities.
    Sum {
        /// The terms.
        terms: Vec<TermSpec>,
    },
}

fn log_barrier() -> ConstraintForm {
    ConstraintForm::LogBarrier
}

impl UtilityKind {
    /// The name problem files use (`"state-entropy"`, ...).
    pub fn name(&self) -> String {
        let v = serde_json::to_value(self).unwrap_or_default();
        v.as_object()
            .and_then(|m| m.keys().next().cloned())
            .unwrap_or_default()
    }

    /// Whether the utility is linear in the occupancy (robust DP solves it exactly). A `sum`
    /// is solved as a general utility even when its terms are linear.
    pub fn is_linear(&self) -> bool {
        matches!(self, UtilityKind::Linear { .. })
    }
}

/// One term of a `sum`: a utility and its weight.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TermSpec {
    /// The term's weight (default 1).
    #[serde(default = "one")]
    pub weight: f64,
    /// The term.
    pub kind: UtilityKind,
}

/// One constraint `⟨c_i, λ⟩ ≤ τ_i`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConstraintSpec {
    /// `c_i[s][a]` in the model's sense.
    pub cost: Table2,
    /// `τ_i`.
    pub threshold: f64,
}

/// `[policy]`: the policy class, and where general-utility solvers start.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicySpec {
    /// The parameterization and its own keys.
    pub parameterization: Parameterization,
    /// A JSON file whose `policy` field is where general-utility solvers start (a result file
    /// will do), relative to the problem file.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub start: Option<PathBuf>,
}

impl Default for PolicySpec {
    fn default() -> Self {
        PolicySpec {
            parameterization: Parameterization::Direct { floor: 0.0 },
            start: None,
        }
    }
}

/// `[policy] parameterization`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub enum Parameterization {
    /// `θ = π`, each row on the simplex.
    Direct {
        /// A floor on every offered action's probability, in `[0, 1/actions]` (default 0).
        #[serde(default)]
        floor: f64,
    },
    /// `π(a|s) ∝ exp θ(s, a)`, `|θ| ≤ bound`.
    Softmax {
        /// The box on `θ` (default 10).
        #[serde(default = "ten_f")]
        bound: f64,
    },
    /// `π(a|s) ∝ exp ⟨φ(s, a), θ⟩`, `|θ| ≤ bound`.
    LogLinear {
        /// Features `φ[s][a][d]`.
        features: Vec<Vec<Vec<f64>>>,
        /// The box on `θ` (default 10).
        #[serde(default = "ten_f")]
        bound: f64,
    },
}

fn ten_f() -> f64 {
    10.0
}

/// `[solver]`: the algorithm with its settings, and the keys every algorithm shares.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SolverSpec {
    /// The algorithm and its own settings (default: by the utility, see
    /// [`ProblemSpec::algorithm`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub algorithm: Option<Algorithm>,
    /// Seed of the random streams (sampling, random starts).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// Observers (the log, the progress bar) see every `log_every`-th iteration, the start and
    /// the last (`0`: the start and the last only); default every iteration.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub log_every: Option<usize>,
}

impl SolverSpec {
    /// Runs `name` instead of the algorithm named here. Robust DP methods share their
    /// settings, which carry over; any other change starts from the new algorithm's defaults,
    /// and the returned note says which settings were set aside.
    pub fn replace_algorithm(&mut self, name: AlgorithmName) -> Option<String> {
        let old = self.algorithm.take();
        let (new, note) = match old {
            Some(a) if a.name() == name => (a, None),
            Some(a) if a.name().is_dynamic_programming() && name.is_dynamic_programming() => {
                let s = match a {
                    Algorithm::Ppi(s)
                    | Algorithm::RobustVi(s)
                    | Algorithm::RobustViGs(s)
                    | Algorithm::RobustMpi(s) => s,
                    _ => unreachable!("a robust DP variant"),
                };
                (Algorithm::from_dp(name, s), None)
            }
            Some(a) => (
                name.default_settings(),
                Some(format!(
                    "{name} runs with its default settings; the [solver] settings of {} are set aside",
                    a.name()
                )),
            ),
            None => (name.default_settings(), None),
        };
        self.algorithm = Some(new);
        note
    }
}

/// `[solver] algorithm`, with the settings of that algorithm only.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Algorithm {
    /// Partial policy iteration (robust DP, linear utility).
    Ppi(DpSettings),
    /// Robust value iteration, Jacobi.
    RobustVi(DpSettings),
    /// Robust value iteration, Gauss-Seidel.
    RobustViGs(DpSettings),
    /// Robust modified policy iteration.
    RobustMpi(DpSettings),
    /// The paper's two-phase stochastic gradient descent-ascent.
    Algorithm1(Algorithm1Settings),
    /// The paper's global method for s-rectangular polyhedral sets.
    Algorithm2(Algorithm2Settings),
    /// Projected gradient on the worst case (a local method).
    DoubleLoop(DoubleLoopSettings),
}

/// The names of the algorithms, for command lines and menus.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "kebab-case")]
pub enum AlgorithmName {
    /// Partial policy iteration.
    Ppi,
    /// Robust value iteration.
    RobustVi,
    /// Robust value iteration, Gauss-Seidel.
    RobustViGs,
    /// Robust modified policy iteration.
    RobustMpi,
    /// Algorithm 1.
    Algorithm1,
    /// Algorithm 2.
    Algorithm2,
    /// The double loop.
    DoubleLoop,
}

impl AlgorithmName {
    /// The algorithm with its default settings.
    pub fn default_settings(self) -> Algorithm {
        use crate::solve::robust_dp::DpMethod;
        let dp = |method| DpSettings {
            method,
            ..DpSettings::default()
        };
        match self {
            AlgorithmName::Ppi => Algorithm::Ppi(dp(DpMethod::PartialPolicyIteration)),
            AlgorithmName::RobustVi => Algorithm::RobustVi(dp(DpMethod::ValueIteration)),
            AlgorithmName::RobustViGs => Algorithm::RobustViGs(dp(DpMethod::GaussSeidel)),
            AlgorithmName::RobustMpi => Algorithm::RobustMpi(dp(DpMethod::ModifiedPolicyIteration)),
            AlgorithmName::Algorithm1 => Algorithm::Algorithm1(Algorithm1Settings::default()),
            AlgorithmName::Algorithm2 => Algorithm::Algorithm2(Algorithm2Settings::default()),
            AlgorithmName::DoubleLoop => Algorithm::DoubleLoop(DoubleLoopSettings::default()),
        }
    }

    /// Whether it is robust DP (linear utilities only).
    pub fn is_dynamic_programming(self) -> bool {
        matches!(
            self,
            AlgorithmName::Ppi
                | AlgorithmName::RobustVi
                | AlgorithmName::RobustViGs
                | AlgorithmName::RobustMpi
        )
    }
}

impl AlgorithmName {
    /// The name problem files and command lines use (`"robust-vi-gs"`).
    pub fn as_str(self) -> &'static str {
        // Checked against serde's names in the tests.
        match self {
            AlgorithmName::Ppi => "ppi",
            AlgorithmName::RobustVi => "robust-vi",
            AlgorithmName::RobustViGs => "robust-vi-gs",
            AlgorithmName::RobustMpi => "robust-mpi",
            AlgorithmName::Algorithm1 => "algorithm1",
            AlgorithmName::Algorithm2 => "algorithm2",
            AlgorithmName::DoubleLoop => "double-loop",
        }
    }
}

impl std::fmt::Display for AlgorithmName {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl Algorithm {
    /// The robust DP variant `name` with settings `s` (`ppi` when `name` is not robust DP).
    pub fn from_dp(name: AlgorithmName, s: DpSettings) -> Self {
        match name {
            AlgorithmName::RobustVi => Algorithm::RobustVi(s),
            AlgorithmName::RobustViGs => Algorithm::RobustViGs(s),
            AlgorithmName::RobustMpi => Algorithm::RobustMpi(s),
            _ => Algorithm::Ppi(s),
        }
    }

    /// Which algorithm.
    pub fn name(&self) -> AlgorithmName {
        match self {
            Algorithm::Ppi(_) => AlgorithmName::Ppi,
            Algorithm::RobustVi(_) => AlgorithmName::RobustVi,
            Algorithm::RobustViGs(_) => AlgorithmName::RobustViGs,
            Algorithm::RobustMpi(_) => AlgorithmName::RobustMpi,
            Algorithm::Algorithm1(_) => AlgorithmName::Algorithm1,
            Algorithm::Algorithm2(_) => AlgorithmName::Algorithm2,
            Algorithm::DoubleLoop(_) => AlgorithmName::DoubleLoop,
        }
    }
}

/// The name serde gives a unit variant (`"s-rect-l1"`).
#[cfg(test)]
fn serde_name<T: Serialize>(v: &T) -> String {
    serde_json::to_value(v)
        .ok()
        .and_then(|v| v.as_str().map(str::to_string))
        .unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A DP variant's settings say which method it is, whatever the `method` key said.
    #[test]
    fn default_settings_name_their_algorithm() {
        for name in [
            AlgorithmName::Ppi,
            AlgorithmName::RobustVi,
            AlgorithmName::RobustViGs,
            AlgorithmName::RobustMpi,
            AlgorithmName::Algorithm1,
            AlgorithmName::Algorithm2,
            AlgorithmName::DoubleLoop,
        ] {
            assert_eq!(name.default_settings().name(), name);
            let parsed: AlgorithmName =
                serde_json::from_value(serde_json::Value::String(name.to_string())).unwrap();
            assert_eq!(parsed, name);
            assert_eq!(serde_name(&name), name.as_str());
        }
    }
}
