//! From a [`ProblemSpec`] to the objects the solvers use ([`Built`]): the model, the set, the
//! utility (expert occupancies included), the policy class and the start policy. Every error
//! names the problem, the key and, where the library knows them, the state, action and value.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use super::spec::{
    Initial, MapSpec, Parameterization, ProblemSpec, SetKind, Source, TermSpec, UtilityKind,
};
use crate::ambiguity::{self, RectangularSet, Support};
use crate::eval::{EvalSettings, Evaluator};
use crate::model::{domains, generators, Mdp, Sense};
use crate::policy::{Direct, LogLinear, PolicyParameterization, Softmax};
use crate::utility::{
    Constrained, Distance, EntropyRegularized, KlImitation, Linear, OnTransitions, Shape,
    StateActionEntropy, StateEntropy, Sum, Utility,
};

/// A problem that could not be used: the file (or `problem` for one built in code), the key,
/// and why. `line` and `column` (1-based) locate the value in the file where it is known.
#[derive(Debug, Clone, PartialEq)]
pub struct ProblemError {
    /// The problem file, or `problem`.
    pub file: String,
    /// Where: `[section] key`, `(syntax)`, `(file)`.
    pub field: String,
    /// What is wrong.
    pub message: String,
    /// Line and column of the value in the file, where known.
    pub location: Option<(usize, usize)>,
}

impl std::fmt::Display for ProblemError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.location {
            Some((line, col)) => write!(
                f,
                "{}:{line}:{col}: {}: {}",
                self.file, self.field, self.message
            ),
            None => write!(f, "{}: {}: {}", self.file, self.field, self.message),
        }
    }
}

impl std::error::Error for ProblemError {}

/// A specification checked and built: what every solver and evaluation of the problem needs.
pub struct Built {
    /// The specification it was built from.
    pub spec: ProblemSpec,
    /// The nominal model.
    pub mdp: Mdp,
    /// The ambiguity set around the model's kernel.
    pub set: Box<dyn RectangularSet>,
    /// The utility (with the model's costs on transitions, where it has any).
    pub utility: Arc<dyn Utility>,
    /// The policy class.
    pub policy: Arc<dyn PolicyParameterization>,
    /// `[policy] start`: the policy general-utility solvers start from.
    pub start: Option<Vec<f64>>,
    /// Exact-evaluation settings (the occupancy convention).
    pub eval: EvalSettings,
}

impl Built {
    /// Whether the utility is linear (robust DP applies).
    pub fn is_linear(&self) -> bool {
        self.utility.linear_cost().is_some()
    }

    /// An error about a key of this problem.
    pub fn error(&self, field: &str, message: impl Into<String>) -> ProblemError {
        self.spec.error(field, message)
    }
}

impl ProblemSpec {
    /// The name errors give this problem: its file, or `problem`.
    pub fn origin(&self) -> String {
        self.file
            .as_ref()
            .map_or_else(|| "problem".to_string(), |f| f.display().to_string())
    }

    /// An error about a key of this problem.
    pub fn error(&self, field: &str, message: impl Into<String>) -> ProblemError {
        ProblemError {
            file: self.origin(),
            field: field.into(),
            message: message.into(),
            location: self
                .text
                .as_deref()
                .and_then(|t| crate::io::problem::locate(t, field)),
        }
    }

    /// Where relative paths are read from.
    fn base(&self) -> PathBuf {
        self.file
            .as_ref()
            .and_then(|f| f.parent())
            .map_or_else(|| PathBuf::from("."), Path::to_path_buf)
    }

    /// Checks the specification against its model and builds the solvers' objects.
    pub fn build(&self) -> Result<Built, ProblemError> {
        self.build_on(self.build_mdp()?)
    }

    /// The model the `[mdp]` section describes.
    pub fn build_model(&self) -> Result<Mdp, ProblemError> {
        self.build_mdp()
    }

    /// What a user should know before the set is built on `mdp`, if anything: today, that
    /// `support = "full"` (the default) lets nature reach every state from every pair, so its
    /// kernel lists `S·A·S` entries, where that is at least [`FULL_SUPPORT_NOTE_ENTRIES`] and
    /// ten times the model's own (a sparse model: a run then needs far more time and memory
    /// than the model suggests). A pattern too large to build is not noted: building refuses
    /// it with its own error.
    pub fn note_for(&self, mdp: &Mdp) -> Option<String> {
        let amb = &self.ambiguity;
        if amb.support != Support::Full || amb.set == SetKind::None {
            return None;
        }
        let own = mdp.kernel().pattern().nnz() as u64;
        let full = ambiguity::full_support_entries(mdp.kernel().pattern()).ok()?;
        if full < FULL_SUPPORT_NOTE_ENTRIES || full < own.saturating_mul(10) {
            return None;
        }
        Some(format!(
            "[ambiguity] support = \"full\" (the default) lets nature move mass to every \
             state, so its kernel lists S·A·S = {} entries, {}× the model's {}; \
             support = \"nominal\" keeps nature to the next states the model lists",
            thousands(full),
            full / own.max(1),
            thousands(own),
        ))
    }

    /// [`Self::build`] on a model given as it is (one built in code or from arrays): the
    /// `[mdp]` section is not read.
    pub fn build_on(&self, mdp: Mdp) -> Result<Built, ProblemError> {
        let err = |field: &str, message: String| self.error(field, message);
        let amb = &self.ambiguity;
        let set = ambiguity::build_kind(amb.set, mdp.kernel(), &amb.radius, amb.support, amb.floor)
            .map_err(|e| {
                use ambiguity::AmbiguityError as A;
                let key = match e {
                    A::Size(_) => "[ambiguity] support",
                    A::Radius { .. } | A::RadiusCount { .. } => "[ambiguity] radius",
                    A::Floor { .. } | A::FloorValue { .. } | A::NominalOutside { .. } => {
                        "[ambiguity] floor"
                    }
                    A::UnknownSet { .. } | A::Unsupported { .. } => "[ambiguity] set",
                };
                err(key, e.to_string())
            })?;
        if amb.set == SetKind::None
            && !matches!(amb.radius, ambiguity::Radius::Scalar(r) if r == 0.0)
        {
            return Err(err(
                "[ambiguity] radius",
                format!(
                    "{}: set \"none\" has no radius (name a set, or leave the radius out)",
                    match &amb.radius {
                        ambiguity::Radius::Scalar(r) => r.to_string(),
                        _ => "radii per state or pair".to_string(),
                    }
                ),
            ));
        }
        let eval = EvalSettings {
            occupancy: self.utility.occupancy,
            ..EvalSettings::default()
        };
        let utility: Arc<dyn Utility> =
            Arc::from(self.build_utility(&self.utility.kind, &mdp, &eval, "[utility]")?);
        let policy = self.build_policy(&mdp)?;
        let start = match &self.policy.start {
            None => None,
            Some(f) => {
                let file = self.base().join(f);
                let text = std::fs::read_to_string(&file)
                    .map_err(|e| err("[policy] start", format!("{}: {e}", file.display())))?;
                let pi = super::read_policy(&text, &mdp, &file.display().to_string())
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
        Ok(Built {
            spec: self.clone(),
            mdp,
            set,
            utility,
            policy,
            start,
            eval,
        })
    }

    fn build_policy(&self, mdp: &Mdp) -> Result<Arc<dyn PolicyParameterization>, ProblemError> {
        let err = |field: &str, message: String| self.error(field, message);
        let shape = Shape::new(mdp.n_states(), mdp.n_actions());
        let mask = mdp.action_mask();
        let bound_ok = |bound: f64| {
            if bound.is_finite() && bound > 0.0 {
                Ok(())
            } else {
                Err(err("[policy] bound", format!("{bound} must be positive")))
            }
        };
        Ok(match &self.policy.parameterization {
            Parameterization::Direct { floor } => {
                if !(*floor >= 0.0 && floor * mdp.n_actions() as f64 <= 1.0) {
                    return Err(err(
                        "[policy] floor",
                        format!("{floor} must lie in [0, 1/actions]"),
                    ));
                }
                Arc::new(Direct::new(shape, *floor).masked(mask))
            }
            Parameterization::Softmax { bound } => {
                bound_ok(*bound)?;
                Arc::new(Softmax::new(shape, *bound).masked(mask))
            }
            Parameterization::LogLinear { features, bound } => {
                bound_ok(*bound)?;
                let dim = features
                    .first()
                    .and_then(|r| r.first())
                    .map_or(0, |x| x.len());
                let flat = flatten3(features, mdp.n_states(), mdp.n_actions(), dim)
                    .map_err(|m| err("[policy] features", m))?;
                if let Some(i) = flat.iter().position(|x| !x.is_finite()) {
                    return Err(err(
                        "[policy] features",
                        format!("entry {i} = {} is not finite", flat[i]),
                    ));
                }
                Arc::new(LogLinear::new(shape, dim, flat, *bound).masked(mask))
            }
        })
    }

    fn build_mdp(&self) -> Result<Mdp, ProblemError> {
        let m = &self.mdp;
        let err = |field: &str, message: String| self.error(field, message);
        let name = source_name(&m.source);
        let need_gamma = || {
            m.gamma
                .ok_or_else(|| err("[mdp] gamma", format!("required for source {name:?}")))
        };
        let base = self.base();
        let model_err = |e: crate::model::ModelError| err("[mdp]", e.to_string());
        let fixed_sense = |sense: Sense| -> Result<(), ProblemError> {
            match m.sense {
                Some(s) if s != sense => Err(err(
                    "[mdp] sense",
                    format!(
                        "{s:?}: a {name} model is in the {} sense",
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
        let read = |p: &Path| {
            let file = base.join(p);
            std::fs::read_to_string(&file)
                .map(|t| (t, file.clone()))
                .map_err(|e| err("[mdp] path", format!("{}: {e}", file.display())))
        };
        if let Some(g) = m.gamma {
            crate::model::check_gamma(g).map_err(|e| err("[mdp] gamma", e.to_string()))?;
        }
        // A domain's bad parameter at its own key; its other errors at `other`.
        let domain_err = |other: &str, e: domains::DomainError| match e {
            domains::DomainError::Parameter { key, message, .. } => {
                err(&format!("[mdp] {key}"), message)
            }
            e => err(other, e.to_string()),
        };
        let mut mdp = match &m.source {
            Source::Craam { path } => {
                fixed_sense(Sense::Reward)?;
                // Read block by block: the whole text is never held.
                let file = base.join(path);
                let at = |e: String| err("[mdp] path", format!("{}: {e}", file.display()));
                let f = std::fs::File::open(&file).map_err(|e| at(e.to_string()))?;
                crate::model::craam::read(f, need_gamma()?).map_err(|e| at(e.to_string()))?
            }
            Source::Json { path } => {
                let (text, file) = read(path)?;
                let mdp = crate::model::json::parse(&text, m.gamma)
                    .map_err(|e| err("[mdp] path", format!("{}: {e}", file.display())))?;
                fixed_sense(mdp.sense())?;
                mdp
            }
            Source::Npy { path } => {
                let mdp = crate::model::npy::read_dir(&base.join(path), need_gamma()?)
                    .map_err(|e| err("[mdp] path", e.to_string()))?;
                fixed_sense(mdp.sense())?;
                mdp
            }
            Source::Garnet {
                states,
                actions,
                branching,
                seed,
            } => {
                let (ns, na) = (*states, *actions);
                let b = branching.unwrap_or(ns.min(3));
                if ns == 0 || na == 0 || b == 0 || b > ns {
                    let key = if ns == 0 {
                        "[mdp] states"
                    } else if na == 0 {
                        "[mdp] actions"
                    } else {
                        "[mdp] branching"
                    };
                    return Err(err(
                        key,
                        format!("garnet needs states ≥ 1, actions ≥ 1 and 1 ≤ branching ≤ states (got {ns}, {na}, {b})"),
                    ));
                }
                let g = need_gamma()?;
                crate::model::check_gamma(g).map_err(model_err)?;
                let sense = m.sense.unwrap_or(Sense::Cost);
                generators::try_garnet(ns, na, b, g, *seed, sense)
                    .map_err(|e| err("[mdp] states", e.to_string()))?
            }
            Source::RiverSwim { states } => {
                fixed_sense(Sense::Reward)?;
                if *states < 2 {
                    return Err(err(
                        "[mdp] states",
                        format!("{states}: river-swim needs at least 2 states"),
                    ));
                }
                domains::river_swim(*states, need_gamma()?)
                    .map_err(|e| err("[mdp] states", e.to_string()))?
            }
            Source::MachineReplacement {} => {
                fixed_sense(Sense::Reward)?;
                domains::machine_replacement(need_gamma()?).map_err(model_err)?
            }
            Source::GridWorld {} => {
                fixed_sense(Sense::Reward)?;
                domains::grid_world(m.gamma.unwrap_or(0.9)).map_err(model_err)?
            }
            Source::FrozenLake { map, slippery } => {
                fixed_sense(Sense::Reward)?;
                let rows: Vec<String> = match map {
                    MapSpec::Name(n) if n == "4x4" => domains::FROZEN_LAKE_4X4
                        .iter()
                        .map(|s| s.to_string())
                        .collect(),
                    MapSpec::Name(n) if n == "8x8" => domains::FROZEN_LAKE_8X8
                        .iter()
                        .map(|s| s.to_string())
                        .collect(),
                    MapSpec::Name(n) => {
                        return Err(err(
                            "[mdp] map",
                            format!("{n:?}: use \"4x4\", \"8x8\" or a list of rows"),
                        ))
                    }
                    MapSpec::Rows(r) => r.clone(),
                };
                let refs: Vec<&str> = rows.iter().map(String::as_str).collect();
                domains::frozen_lake(&refs, *slippery, need_gamma()?)
                    .map_err(|e| domain_err("[mdp] map", e))?
            }
            Source::Inventory {
                capacity,
                max_demand,
                price,
                unit_cost,
                fixed_cost,
                holding_cost,
            } => {
                fixed_sense(Sense::Reward)?;
                let spec = domains::Inventory {
                    capacity: *capacity,
                    max_demand: *max_demand,
                    price: *price,
                    unit_cost: *unit_cost,
                    fixed_cost: *fixed_cost,
                    holding_cost: *holding_cost,
                };
                domains::inventory(&spec, need_gamma()?).map_err(|e| domain_err("[mdp]", e))?
            }
            Source::PaperAppendixA {} => {
                fixed_sense(Sense::Cost)?;
                generators::paper_appendix_a()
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

    /// The utility `u`, at `at` (`[utility]`, `[utility] terms[1]`, ...).
    fn build_utility(
        &self,
        u: &UtilityKind,
        mdp: &Mdp,
        eval: &EvalSettings,
        at: &str,
    ) -> Result<Box<dyn Utility>, ProblemError> {
        let err =
            |field: &str, message: String| self.error(&field.replacen("[utility]", at, 1), message);
        let err = &err;
        let (ns, na) = (mdp.n_states(), mdp.n_actions());
        let sign = mdp.sense().sign();
        let given_cost = match u {
            UtilityKind::Linear { cost }
            | UtilityKind::Constrained { cost, .. }
            | UtilityKind::EntropyRegularized { cost, .. } => Some(cost),
            _ => None,
        };
        // The model's own cost, where it sits on the transitions, joins the utility as a term
        // that moves with the kernel (SPEC §1); the utility's per-pair part is then 0.
        let on_transitions = match (given_cost, mdp.transition_cost()) {
            (Some(None), Some(tc)) => Some(tc.clone()),
            _ => None,
        };
        let cost = || -> Result<Vec<f64>, ProblemError> {
            match given_cost {
                Some(Some(c)) => Ok(flatten2(c, ns, na, "[utility] cost", err)?
                    .into_iter()
                    .map(|x| sign * x)
                    .collect()),
                _ if on_transitions.is_some() => Ok(vec![0.0; ns * na]),
                _ => Ok(mdp.cost().to_vec()),
            }
        };
        let expert = |e: &Vec<Vec<f64>>| -> Result<Vec<f64>, ProblemError> {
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
        let positive = |m: f64| -> Result<f64, ProblemError> {
            if !(m.is_finite() && m > 0.0) {
                return Err(err("[utility] mu", format!("{m} must be positive")));
            }
            Ok(m)
        };
        let utility: Box<dyn Utility> = match u {
            UtilityKind::Linear { .. } => Box::new(Linear::new(cost()?)),
            UtilityKind::StateEntropy {} => Box::new(StateEntropy),
            UtilityKind::StateActionEntropy {} => {
                Box::new(StateActionEntropy::masked(mdp.action_mask()))
            }
            UtilityKind::KlImitation { expert_policy } => {
                // Pairs the expert never reaches (unreachable states under the nominal kernel)
                // get the floor δ of SPEC §4, so that the divergence of a policy that reaches
                // them stays finite; every other entry is the expert's occupancy as computed.
                let mut e = expert(expert_policy)?;
                let delta = crate::eval::BOUNDARY_FLOOR * e.iter().sum::<f64>();
                let mask = mdp.action_mask();
                for (i, x) in e.iter_mut().enumerate() {
                    if *x <= 0.0 && mask.allows(i) {
                        *x = delta;
                    }
                }
                Box::new(KlImitation::new(e).masked(mask))
            }
            UtilityKind::Distance { expert_policy } => {
                Box::new(Distance::new(expert(expert_policy)?))
            }
            UtilityKind::EntropyRegularized { mu, .. } => {
                Box::new(EntropyRegularized::new(cost()?, positive(*mu)?).masked(mdp.action_mask()))
            }
            UtilityKind::Constrained {
                constraints,
                form,
                mu,
                ..
            } => {
                if constraints.is_empty() {
                    return Err(err(
                        "[utility] constraints",
                        "constrained needs at least one {cost, threshold}".into(),
                    ));
                }
                let mut cons = Vec::new();
                for (i, c) in constraints.iter().enumerate() {
                    let field = format!("[utility] constraints[{i}].cost");
                    let v = flatten2(&c.cost, ns, na, &field, err)?;
                    if !c.threshold.is_finite() {
                        return Err(err(
                            &format!("[utility] constraints[{i}].threshold"),
                            format!("{} is not finite", c.threshold),
                        ));
                    }
                    cons.push((
                        v.into_iter().map(|x| sign * x).collect(),
                        sign * c.threshold,
                    ));
                }
                Box::new(Constrained::new(cost()?, cons, positive(*mu)?, *form))
            }
            UtilityKind::Sum { terms } => {
                if terms.is_empty() {
                    return Err(err("[utility] terms", "sum needs at least one term".into()));
                }
                let mut built = Vec::new();
                for (i, TermSpec { weight, kind }) in terms.iter().enumerate() {
                    let here = format!("{at} terms[{i}]");
                    let b = self.build_utility(kind, mdp, eval, &here)?;
                    built.push((*weight, b));
                }
                Box::new(Sum::new(built).map_err(|e| err("[utility] terms", e.to_string()))?)
            }
        };
        Ok(match on_transitions {
            Some(tc) => Box::new(OnTransitions::new(utility, tc)),
            None => utility,
        })
    }
}

/// The name a problem file gives a source (`"garnet"`).
pub fn source_name(s: &Source) -> String {
    let v = serde_json::to_value(s).unwrap_or_default();
    v.as_object()
        .and_then(|m| m.keys().next().cloned())
        .unwrap_or_default()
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

/// `support = "full"` is noted ([`ProblemSpec::note_for`]) from this many entries of nature's
/// kernel.
pub const FULL_SUPPORT_NOTE_ENTRIES: u64 = 10_000_000;

/// `n` with thousands separated by commas.
fn thousands(n: u64) -> String {
    let digits = n.to_string();
    let mut out = String::new();
    for (i, c) in digits.chars().enumerate() {
        if i > 0 && (digits.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(c);
    }
    out
}
