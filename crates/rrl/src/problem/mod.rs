//! The whole-problem API: a typed specification ([`ProblemSpec`]), the objects built from it
//! ([`Built`]), and runs that return a typed [`Report`].
//!
//! ```text
//! ProblemSpec ──build()──▶ Built ──solve / evaluate / certify──▶ Report
//! ```
//!
//! Problem files (TOML) are read into a [`ProblemSpec`] and reports written as result JSON
//! by [`crate::io`], which sits on top of this module; nothing here reads or writes those
//! formats.

mod build;
mod report;
mod run;
mod spec;

pub use crate::solve::{History, IterRecord, JsonlLog, Limits, Observer, Status};
pub use build::{source_name, Built, ProblemError, FULL_SUPPORT_NOTE_ENTRIES};
pub use report::{Certificate, Command, ObjectiveSense, Report, Settings};
pub use run::{certify, certify_policy, evaluate, solve, RunError};
pub use spec::{
    Algorithm, AlgorithmName, AmbiguitySpec, ConstraintSpec, Initial, MapSpec, ModelSpec,
    Parameterization, PolicySpec, ProblemSpec, SetKind, SolverSpec, Source, SourceText, Table2,
    TermSpec, UtilityKind, UtilitySpec,
};

use crate::model::Mdp;

/// Reads the `policy` field of any JSON text (a result file or `{"policy": [[...]]}`),
/// checking its shape against `mdp` and that every row is a distribution over the offered
/// actions; `file` names the text in errors. Returns `π[s·A + a]`, each row renormalized.
pub fn read_policy(text: &str, mdp: &Mdp, file: &str) -> Result<Vec<f64>, String> {
    let v: PolicyField = serde_json::from_str(text).map_err(|e| format!("{file}: {e}"))?;
    check_policy(v, mdp, file)
}

/// [`read_policy`] from a reader (a file): the document is read as it streams by, never
/// whole in memory (a result file may be 100 MB of kernel after its policy).
pub fn read_policy_from(
    reader: impl std::io::Read,
    mdp: &Mdp,
    file: &str,
) -> Result<Vec<f64>, String> {
    let reader = std::io::BufReader::with_capacity(1 << 20, reader);
    let v: PolicyField = serde_json::from_reader(reader).map_err(|e| format!("{file}: {e}"))?;
    check_policy(v, mdp, file)
}

/// The `policy` field of a JSON document: the other fields (a result's kernel may be 100 MB)
/// are skipped as they are read, never built.
#[derive(serde::Deserialize)]
struct PolicyField {
    #[serde(default, deserialize_with = "policy_rows")]
    policy: Option<Vec<Vec<f64>>>,
}

fn policy_rows<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<Vec<Vec<f64>>>, D::Error> {
    use serde::de::{Deserialize, Error};
    Vec::<Vec<f64>>::deserialize(d)
        .map(Some)
        .map_err(|e| D::Error::custom(format!("field policy: {e} (expected [s][a] numbers)")))
}

fn check_policy(v: PolicyField, mdp: &Mdp, file: &str) -> Result<Vec<f64>, String> {
    let rows = v
        .policy
        .ok_or_else(|| format!("{file}: no \"policy\" field"))?;
    let (ns, na) = (mdp.n_states(), mdp.n_actions());
    if rows.len() != ns {
        return Err(format!(
            "{file}: field policy: {} rows, the model has {ns} states",
            rows.len()
        ));
    }
    for (s, r) in rows.iter().enumerate() {
        if r.len() != na {
            return Err(format!(
                "{file}: field policy: state {s} has {} entries, the model has {na} actions",
                r.len()
            ));
        }
        if let Some(a) = r.iter().position(|&x| !(x.is_finite() && x >= 0.0)) {
            return Err(format!(
                "{file}: field policy: (s={s}, a={a}) = {} is not a probability",
                r[a]
            ));
        }
        if let Some(a) = (0..na).find(|&a| r[a] > 0.0 && !mdp.is_available(s, a)) {
            return Err(format!(
                "{file}: field policy: (s={s}, a={a}) = {}: state {s} does not offer action {a}",
                r[a]
            ));
        }
        let sum: f64 = r.iter().sum();
        if (sum - 1.0).abs() > 1e-6 {
            return Err(format!(
                "{file}: field policy: state {s} sums to {sum}, not 1"
            ));
        }
    }
    // Sized up front: a policy the size of the model's pairs, not a doubled buffer.
    let mut pi = Vec::with_capacity(ns * na);
    for r in rows {
        let s: f64 = r.iter().sum();
        pi.extend(r.into_iter().map(|x| x / s));
    }
    Ok(pi)
}
