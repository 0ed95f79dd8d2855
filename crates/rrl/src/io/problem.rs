//! Problem files (TOML): `[mdp]`, `[ambiguity]`, `[utility]`, `[policy]`, `[solver]`.
//! The format is documented in `docs/problem-format.md`; every error names the file and the
//! field (and, where the library knows it, the state, action and value).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::Deserialize;

use crate::ambiguity::{self, Radius, RectangularSet, Support};
use crate::eval::{EvalSettings, Evaluator, OccupancyMode};
use crate::model::{domains, generators, Mdp, Sense};
use crate::policy::{Direct, LogLinear, PolicyParameterization, Softmax};
use crate::utility::{
    Constrained, ConstraintForm, Distance, EntropyRegularized, KlImitation, Linear, OnTransitions,
    Shape, StateActionEntropy, StateEntropy, Sum, Utility,
};

/// A problem file that could not be used: the file, the field, and why.
#[derive(Debug, thiserror::Error)]
#[error("{file}: {field}: {message}")]
pub struct ProblemError {
    pub file: String,
    pub field: String,
    pub message: String,
}

/// `initial = "uniform"`, a list of probabilities, or a state index.
#[derive(Clone, Debug, PartialEq, Deserialize, serde::Serialize)]
#[serde(untagged)]
pub enum Initial {
    Name(String),
    Index(usize),
    List(Vec<f64>),
}

/// A FrozenLake map: `"4x4"`, `"8x8"` or rows of `S`/`F`/`H`/`G`.
#[derive(Clone, Debug, PartialEq, Deserialize, serde::Serialize)]
#[serde(untagged)]
pub enum MapSpec {
    Name(String),
    Rows(Vec<String>),
}

/// `[mdp]`.
#[derive(Clone, Debug, Default, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct MdpSpec {
    pub source: String,
    pub path: Option<PathBuf>,
    pub gamma: Option<f64>,
    pub sense: Option<Sense>,
    pub initial: Option<Initial>,
    pub states: Option<usize>,
    pub actions: Option<usize>,
    pub branching: Option<usize>,
    pub seed: Option<u64>,
    pub map: Option<MapSpec>,
    pub slippery: Option<bool>,
    pub capacity: Option<usize>,
    pub max_demand: Option<usize>,
    pub price: Option<f64>,
    pub unit_cost: Option<f64>,
    pub fixed_cost: Option<f64>,
    pub holding_cost: Option<f64>,
}

/// `[ambiguity]`.
#[derive(Clone, Debug, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct AmbiguitySpec {
    pub set: String,
    pub radius: Radius,
    pub support: Support,
    pub floor: f64,
}

impl Default for AmbiguitySpec {
    fn default() -> Self {
        AmbiguitySpec {
            set: "none".into(),
            radius: Radius::Scalar(0.0),
            support: Support::Full,
            floor: 0.0,
        }
    }
}

/// One constraint `⟨c_i, λ⟩ ≤ τ_i` of `[utility]`.
#[derive(Clone, Debug, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct ConstraintSpec {
    pub cost: Vec<Vec<f64>>,
    pub threshold: f64,
}

/// `[utility]`.
#[derive(Clone, Debug, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct UtilitySpec {
    pub kind: String,
    pub occupancy: OccupancyMode,
    /// `c[s][a]` in the model's sense (default: the model's own costs or rewards).
    pub cost: Option<Vec<Vec<f64>>>,
    /// `π_E[s][a]`; its occupancy under the nominal kernel is `λ_E`.
    pub expert_policy: Option<Vec<Vec<f64>>>,
    pub constraints: Vec<ConstraintSpec>,
    pub form: ConstraintForm,
    pub mu: Option<f64>,
    /// For `sum`: the terms, each a utility table with its `weight`.
    pub terms: Vec<UtilitySpec>,
    /// This term's weight inside a `sum` (default 1).
    pub weight: f64,
}

impl Default for UtilitySpec {
    fn default() -> Self {
        UtilitySpec {
            kind: "linear".into(),
            occupancy: OccupancyMode::Unnormalized,
            cost: None,
            expert_policy: None,
            constraints: Vec::new(),
            form: ConstraintForm::LogBarrier,
            mu: None,
            terms: Vec::new(),
            weight: 1.0,
        }
    }
}

/// `[policy]`.
#[derive(Clone, Debug, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicySpec {
    pub parameterization: String,
    pub bound: f64,
    pub floor: f64,
    /// Features `φ[s][a][d]` for `log-linear`.
    pub features: Option<Vec<Vec<Vec<f64>>>>,
    /// A JSON file whose `policy` field is where general-utility solvers start (a result file
    /// will do), relative to the problem file.
    pub start: Option<String>,
}

impl Default for PolicySpec {
    fn default() -> Self {
        PolicySpec {
            parameterization: "direct".into(),
            bound: 10.0,
            floor: 0.0,
            features: None,
            start: None,
        }
    }
}

/// `[solver]`: the common keys; everything else goes to the algorithm's own settings.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct SolverSpec {
    pub algorithm: Option<String>,
    pub seed: Option<u64>,
    /// Observers (the log, the progress bar) see every `log_every`-th iteration, the start and
    /// the last (`0`: the start and the last only); default every iteration.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub log_every: Option<usize>,
    /// The algorithm's own keys (and `tolerance`, `max_iterations`), checked by its settings.
    pub settings: toml::Table,
}

/// A parsed and built problem.
pub struct LoadedProblem {
    pub file: PathBuf,
    pub mdp: Mdp,
    pub set: Box<dyn RectangularSet>,
    pub utility: Arc<dyn Utility>,
    pub utility_spec: UtilitySpec,
    pub policy: Arc<dyn PolicyParameterization>,
    /// `[policy] start`: the policy general-utility solvers start from.
    pub start: Option<Vec<f64>>,
    pub eval: EvalSettings,
    pub solver: SolverSpec,
    pub spec: toml::Table,
}

impl LoadedProblem {
    /// Whether the utility is linear (robust DP applies).
    pub fn is_linear(&self) -> bool {
        self.utility.linear_cost().is_some()
    }
    /// An error about a field of this file.
    pub fn error(&self, field: &str, message: impl Into<String>) -> ProblemError {
        ProblemError {
            file: self.file.display().to_string(),
            field: field.into(),
            message: message.into(),
        }
    }
}

/// Reads and builds a problem file.
pub fn load(path: &Path) -> Result<LoadedProblem, ProblemError> {
    let file = path.display().to_string();
    let err = |field: &str, message: String| ProblemError {
        file: file.clone(),
        field: field.into(),
        message,
    };
    let text = std::fs::read_to_string(path).map_err(|e| err("(file)", e.to_string()))?;
    let table: toml::Table =
        toml::from_str(&text).map_err(|e| err("(syntax)", e.to_string().trim().to_string()))?;
    for key in table.keys() {
        if !["mdp", "ambiguity", "utility", "policy", "solver"].contains(&key.as_str()) {
            return Err(err(
                key,
                "unknown section (expected mdp, ambiguity, utility, policy, solver)".into(),
            ));
        }
    }
    fn section<T: for<'de> Deserialize<'de> + Default>(
        table: &toml::Table,
        name: &str,
        err: &dyn Fn(&str, String) -> ProblemError,
    ) -> Result<T, ProblemError> {
        match table.get(name) {
            None => Ok(T::default()),
            Some(v) => v
                .clone()
                .try_into()
                .map_err(|e: toml::de::Error| err(&format!("[{name}]"), e.message().to_string())),
        }
    }
    let mdp_spec: MdpSpec = match table.get("mdp") {
        None => return Err(err("[mdp]", "missing section".into())),
        Some(_) => section(&table, "mdp", &err)?,
    };
    let amb: AmbiguitySpec = section(&table, "ambiguity", &err)?;
    let util: UtilitySpec = section(&table, "utility", &err)?;
    let pol: PolicySpec = section(&table, "policy", &err)?;
    let mut solver = SolverSpec::default();
    if let Some(s) = table.get("solver") {
        let mut t = s
            .as_table()
            .cloned()
            .ok_or_else(|| err("[solver]", "must be a table".into()))?;
        if let Some(a) = t.remove("algorithm") {
            solver.algorithm = Some(
                a.as_str()
                    .ok_or_else(|| err("[solver] algorithm", "must be a string".into()))?
                    .to_string(),
            );
        }
        // `[solver] key`: a non-negative integer, when given.
        let mut count = |key: &str| -> Result<Option<u64>, ProblemError> {
            t.remove(key)
                .map(|v| {
                    v.as_integer()
                        .filter(|n| *n >= 0)
                        .map(|n| n as u64)
                        .ok_or_else(|| {
                            err(
                                &format!("[solver] {key}"),
                                format!("{v} is not a non-negative integer"),
                            )
                        })
                })
                .transpose()
        };
        solver.seed = count("seed")?;
        solver.log_every = count("log_every")?.map(|n| n as usize);
        solver.settings = t;
    }
    let base = path.parent().unwrap_or(Path::new("."));
    let mdp = build_mdp(&mdp_spec, base, &err)?;
    let set = ambiguity::build(&amb.set, mdp.kernel(), &amb.radius, amb.support, amb.floor)
        .map_err(|e| err("[ambiguity]", e.to_string()))?;
    let eval = EvalSettings {
        occupancy: util.occupancy,
        ..EvalSettings::default()
    };
    let utility: Arc<dyn Utility> =
        Arc::from(build_utility(&util, &mdp, &eval, &err, "[utility]")?);
    let shape = Shape::new(mdp.n_states(), mdp.n_actions());
    let mask = mdp.action_mask();
    let policy: Arc<dyn PolicyParameterization> = match pol.parameterization.as_str() {
        "direct" => {
            if !(pol.floor >= 0.0 && pol.floor * mdp.n_actions() as f64 <= 1.0) {
                return Err(err(
                    "[policy] floor",
                    format!("{} must lie in [0, 1/actions]", pol.floor),
                ));
            }
            Arc::new(Direct::new(shape, pol.floor).masked(mask))
        }
        "softmax" => {
            if !(pol.bound.is_finite() && pol.bound > 0.0) {
                return Err(err(
                    "[policy] bound",
                    format!("{} must be positive", pol.bound),
                ));
            }
            Arc::new(Softmax::new(shape, pol.bound).masked(mask))
        }
        "log-linear" => {
            let f = pol.features.as_ref().ok_or_else(|| {
                err(
                    "[policy] features",
                    "log-linear needs features[s][a][d]".into(),
                )
            })?;
            let dim = f.first().and_then(|r| r.first()).map_or(0, |x| x.len());
            let flat = flatten3(f, mdp.n_states(), mdp.n_actions(), dim)
                .map_err(|m| err("[policy] features", m))?;
            Arc::new(LogLinear::new(shape, dim, flat, pol.bound).masked(mask))
        }
        other => {
            return Err(err(
                "[policy] parameterization",
                format!("{other:?} is not one of direct, softmax, log-linear"),
            ))
        }
    };
    let start = match &pol.start {
        None => None,
        Some(f) => {
            let file = base.join(f);
            let text = std::fs::read_to_string(&file)
                .map_err(|e| err("[policy] start", format!("{}: {e}", file.display())))?;
            let pi = super::result::read_policy(&text, &mdp, &file.display().to_string())
                .map_err(|m| err("[policy] start", m))?;
            if policy.theta_of(&pi).is_none() {
                return Err(err(
                    "[policy] start",
                    format!(
                        "a start policy needs the direct or softmax parameterization, not {}",
                        policy.name()
                    ),
                ));
            }
            Some(pi)
        }
    };
    Ok(LoadedProblem {
        file: path.to_path_buf(),
        mdp,
        set,
        utility,
        utility_spec: util,
        policy,
        start,
        eval,
        solver,
        spec: table,
    })
}

fn flatten3(f: &[Vec<Vec<f64>>], ns: usize, na: usize, dim: usize) -> Result<Vec<f64>, String> {
    if f.len() != ns
        || f.iter()
            .any(|r| r.len() != na || r.iter().any(|x| x.len() != dim))
    {
        return Err(format!("must be shaped [{ns}][{na}][{dim}]"));
    }
    Ok(f.iter().flatten().flatten().copied().collect())
}

fn flatten2(
    v: &[Vec<f64>],
    ns: usize,
    na: usize,
    field: &str,
    err: &dyn Fn(&str, String) -> ProblemError,
) -> Result<Vec<f64>, ProblemError> {
    if v.len() != ns {
        return Err(err(
            field,
            format!("{} rows, expected one per state ({ns})", v.len()),
        ));
    }
    for (s, row) in v.iter().enumerate() {
        if row.len() != na {
            return Err(err(
                field,
                format!(
                    "state {s} has {} entries, expected one per action ({na})",
                    row.len()
                ),
            ));
        }
        if let Some(a) = row.iter().position(|x| !x.is_finite()) {
            return Err(err(
                field,
                format!("(s={s}, a={a}) = {} is not finite", row[a]),
            ));
        }
    }
    Ok(v.iter().flatten().copied().collect())
}

const SOURCES: &str = "craam, npy, json, garnet, river-swim, machine-replacement, frozen-lake, grid-world, inventory, paper-appendix-a";

fn build_mdp(
    m: &MdpSpec,
    base: &Path,
    err: &dyn Fn(&str, String) -> ProblemError,
) -> Result<Mdp, ProblemError> {
    let need_gamma = || {
        m.gamma
            .ok_or_else(|| err("[mdp] gamma", format!("required for source {:?}", m.source)))
    };
    let file = || -> Result<PathBuf, ProblemError> {
        let p = m
            .path
            .as_ref()
            .ok_or_else(|| err("[mdp] path", format!("required for source {:?}", m.source)))?;
        Ok(base.join(p))
    };
    let model_err = |e: crate::model::ModelError| err("[mdp]", e.to_string());
    let fixed_sense = |sense: Sense| -> Result<(), ProblemError> {
        match m.sense {
            Some(s) if s != sense => Err(err(
                "[mdp] sense",
                format!(
                    "{:?}: a {} model is in the {} sense",
                    s,
                    m.source,
                    if sense == Sense::Reward {
                        "reward"
                    } else {
                        "cost"
                    }
                ),
            )),
            _ => Ok(()),
        }
    };
    let mut mdp = match m.source.as_str() {
        "craam" => {
            fixed_sense(Sense::Reward)?;
            let p = file()?;
            let text = std::fs::read_to_string(&p)
                .map_err(|e| err("[mdp] path", format!("{}: {e}", p.display())))?;
            crate::io::craam::parse(&text, need_gamma()?)
                .map_err(|e| err("[mdp] path", format!("{}: {e}", p.display())))?
        }
        "json" => {
            let p = file()?;
            let text = std::fs::read_to_string(&p)
                .map_err(|e| err("[mdp] path", format!("{}: {e}", p.display())))?;
            let mdp = crate::io::model_json::parse(&text, m.gamma)
                .map_err(|e| err("[mdp] path", format!("{}: {e}", p.display())))?;
            fixed_sense(mdp.sense())?;
            mdp
        }
        "npy" => {
            let p = file()?;
            let mdp = crate::io::npy::read_dir(&p, need_gamma()?)
                .map_err(|e| err("[mdp] path", e.to_string()))?;
            fixed_sense(mdp.sense())?;
            mdp
        }
        "garnet" => {
            let ns = m.states.unwrap_or(10);
            let na = m.actions.unwrap_or(3);
            let b = m.branching.unwrap_or(ns.min(3));
            if ns == 0 || na == 0 || b == 0 || b > ns {
                return Err(err(
                    "[mdp] branching",
                    format!("garnet needs states ≥ 1, actions ≥ 1 and 1 ≤ branching ≤ states (got {ns}, {na}, {b})"),
                ));
            }
            let g = need_gamma()?;
            crate::model::check_gamma(g).map_err(model_err)?;
            let mdp = generators::garnet(ns, na, b, g, m.seed.unwrap_or(0));
            match m.sense {
                Some(Sense::Reward) => {
                    let r: Vec<f64> = mdp.cost().to_vec();
                    let dense = mdp.kernel().to_dense();
                    Mdp::from_dense(ns, na, g, mdp.initial().to_vec(), &dense, &r, Sense::Reward)
                        .map_err(model_err)?
                }
                _ => mdp,
            }
        }
        "river-swim" => {
            fixed_sense(Sense::Reward)?;
            domains::river_swim(m.states.unwrap_or(6), need_gamma()?).map_err(model_err)?
        }
        "machine-replacement" => {
            fixed_sense(Sense::Reward)?;
            domains::machine_replacement(need_gamma()?).map_err(model_err)?
        }
        "grid-world" => {
            fixed_sense(Sense::Reward)?;
            domains::grid_world(m.gamma.unwrap_or(0.9)).map_err(model_err)?
        }
        "frozen-lake" => {
            fixed_sense(Sense::Reward)?;
            let rows: Vec<String> = match &m.map {
                None => domains::FROZEN_LAKE_4X4
                    .iter()
                    .map(|s| s.to_string())
                    .collect(),
                Some(MapSpec::Name(n)) if n == "4x4" => domains::FROZEN_LAKE_4X4
                    .iter()
                    .map(|s| s.to_string())
                    .collect(),
                Some(MapSpec::Name(n)) if n == "8x8" => domains::FROZEN_LAKE_8X8
                    .iter()
                    .map(|s| s.to_string())
                    .collect(),
                Some(MapSpec::Name(n)) => {
                    return Err(err(
                        "[mdp] map",
                        format!("{n:?}: use \"4x4\", \"8x8\" or a list of rows"),
                    ))
                }
                Some(MapSpec::Rows(r)) => r.clone(),
            };
            let refs: Vec<&str> = rows.iter().map(String::as_str).collect();
            domains::frozen_lake(&refs, m.slippery.unwrap_or(true), need_gamma()?)
                .map_err(|e| err("[mdp] map", e.to_string()))?
        }
        "inventory" => {
            fixed_sense(Sense::Reward)?;
            let d = domains::Inventory::default();
            let spec = domains::Inventory {
                capacity: m.capacity.unwrap_or(d.capacity),
                max_demand: m.max_demand.unwrap_or(d.max_demand),
                price: m.price.unwrap_or(d.price),
                unit_cost: m.unit_cost.unwrap_or(d.unit_cost),
                fixed_cost: m.fixed_cost.unwrap_or(d.fixed_cost),
                holding_cost: m.holding_cost.unwrap_or(d.holding_cost),
            };
            domains::inventory(&spec, need_gamma()?)
                .map_err(|e| err("[mdp] capacity", e.to_string()))?
        }
        "paper-appendix-a" => {
            fixed_sense(Sense::Cost)?;
            let mdp = generators::paper_appendix_a();
            match m.gamma {
                Some(g) => mdp.with_gamma(g).map_err(model_err)?,
                None => mdp,
            }
        }
        other => {
            return Err(err(
                "[mdp] source",
                format!("{other:?} is not one of {SOURCES}"),
            ))
        }
    };
    if let Some(g) = m.gamma {
        if g != mdp.gamma() {
            mdp = mdp
                .with_gamma(g)
                .map_err(|e| err("[mdp] gamma", e.to_string()))?;
        }
    }
    if let Some(init) = &m.initial {
        let ns = mdp.n_states();
        let rho = match init {
            Initial::Name(n) if n == "uniform" => vec![1.0 / ns as f64; ns],
            Initial::Name(n) => {
                return Err(err(
                    "[mdp] initial",
                    format!("{n:?}: use \"uniform\", a list of probabilities or a state index"),
                ))
            }
            Initial::Index(i) => {
                if *i >= ns {
                    return Err(err(
                        "[mdp] initial",
                        format!("state {i} does not exist ({ns} states)"),
                    ));
                }
                let mut r = vec![0.0; ns];
                r[*i] = 1.0;
                r
            }
            Initial::List(l) => l.clone(),
        };
        mdp = mdp
            .with_initial(rho)
            .map_err(|e| err("[mdp] initial", e.to_string()))?;
    }
    Ok(mdp)
}

fn build_utility(
    u: &UtilitySpec,
    mdp: &Mdp,
    eval: &EvalSettings,
    err: &dyn Fn(&str, String) -> ProblemError,
    at: &str,
) -> Result<Box<dyn Utility>, ProblemError> {
    let err = |field: &str, message: String| err(&field.replacen("[utility]", at, 1), message);
    let err = &err;
    let (ns, na) = (mdp.n_states(), mdp.n_actions());
    let sign = mdp.sense().sign();
    // The model's own cost, where it sits on the transitions, joins the utility as a term
    // that moves with the kernel (SPEC §1); the utility's per-pair part is then 0.
    let on_transitions = match (&u.cost, mdp.transition_cost()) {
        (None, Some(tc))
            if matches!(
                u.kind.as_str(),
                "linear" | "entropy-regularized" | "constrained"
            ) =>
        {
            Some(tc.clone())
        }
        _ => None,
    };
    let cost = || -> Result<Vec<f64>, ProblemError> {
        match &u.cost {
            Some(c) => Ok(flatten2(c, ns, na, "[utility] cost", err)?
                .into_iter()
                .map(|x| sign * x)
                .collect()),
            None if on_transitions.is_some() => Ok(vec![0.0; ns * na]),
            None => Ok(mdp.cost().to_vec()),
        }
    };
    let expert = || -> Result<Vec<f64>, ProblemError> {
        let e = u.expert_policy.as_ref().ok_or_else(|| {
            err(
                "[utility] expert_policy",
                format!("{} needs expert_policy[s][a]", u.kind),
            )
        })?;
        let pi = flatten2(e, ns, na, "[utility] expert_policy", err)?;
        for s in 0..ns {
            let row = &pi[s * na..(s + 1) * na];
            let sum: f64 = row.iter().sum();
            if row.iter().any(|&x| x < 0.0) || (sum - 1.0).abs() > 1e-9 {
                return Err(err(
                    "[utility] expert_policy",
                    format!("state {s}: {row:?} is not a distribution"),
                ));
            }
            if let Some(a) = (0..na).find(|&a| row[a] > 0.0 && !mdp.is_available(s, a)) {
                return Err(err(
                    "[utility] expert_policy",
                    format!(
                        "state {s}, action {a}: probability {} on an action the state does not offer",
                        row[a]
                    ),
                ));
            }
        }
        let mut ev = Evaluator::new(Shape::new(ns, na), eval.clone());
        let lin = Linear::new(vec![0.0; ns * na]);
        let e = ev
            .evaluate(mdp.gamma(), mdp.initial(), mdp.kernel(), &pi, &lin)
            .map_err(|e| err("[utility] expert_policy", e.to_string()))?;
        Ok(e.occupancy.clone())
    };
    let mu = |default: f64| -> Result<f64, ProblemError> {
        let m = u.mu.unwrap_or(default);
        if !(m.is_finite() && m > 0.0) {
            return Err(err("[utility] mu", format!("{m} must be positive")));
        }
        Ok(m)
    };
    let utility: Box<dyn Utility> = match u.kind.as_str() {
        "linear" => Box::new(Linear::new(cost()?)),
        "state-entropy" => Box::new(StateEntropy),
        "state-action-entropy" => Box::new(StateActionEntropy::masked(mdp.action_mask())),
        "kl-imitation" => Box::new(KlImitation::new(expert()?).masked(mdp.action_mask())),
        "distance" => Box::new(Distance::new(expert()?)),
        "entropy-regularized" => Box::new(
            EntropyRegularized::new(cost()?, mu(0.1)?).masked(mdp.action_mask()),
        ),
        "constrained" => {
            if u.constraints.is_empty() {
                return Err(err(
                    "[utility] constraints",
                    "constrained needs at least one {cost, threshold}".into(),
                ));
            }
            let mut cons = Vec::new();
            for (i, c) in u.constraints.iter().enumerate() {
                let field = format!("[utility] constraints[{i}].cost");
                let v = flatten2(&c.cost, ns, na, &field, err)?;
                cons.push((v.into_iter().map(|x| sign * x).collect(), sign * c.threshold));
            }
            Box::new(Constrained::new(cost()?, cons, mu(1.0)?, u.form))
        }
        "sum" => {
            if u.terms.is_empty() {
                return Err(err("[utility] terms", "sum needs at least one term".into()));
            }
            let mut terms = Vec::new();
            for (i, t) in u.terms.iter().enumerate() {
                let here = format!("{at} terms[{i}]");
                let b = build_utility(t, mdp, eval, err, &here)?;
                terms.push((t.weight, b));
            }
            Box::new(Sum::new(terms).map_err(|e| err("[utility] terms", e.to_string()))?)
        }
        other => {
            return Err(err(
                "[utility] kind",
                format!("{other:?} is not one of linear, state-entropy, state-action-entropy, kl-imitation, distance, constrained, entropy-regularized, sum"),
            ))
        }
    };
    Ok(match on_transitions {
        Some(tc) => Box::new(OnTransitions::new(utility, tc)),
        None => utility,
    })
}
