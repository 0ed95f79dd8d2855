//! Result files (JSON), documented in `docs/result-format.md`.

use serde::{Deserialize, Serialize};

use crate::model::{Kernel, Mdp};
use crate::solve::Status;

/// What `rrl solve`, `rrl evaluate` and `rrl certify` write.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Solution {
    pub status: Status,
    pub message: String,
    /// `solve`, `evaluate` or `certify`.
    pub command: String,
    pub algorithm: String,
    /// The objective the solver reports: for a linear utility `ρᵀv` in the model's sense;
    /// otherwise `f(λ)` as minimized.
    pub objective: f64,
    /// `"reward"` when the objective and bounds are rewards (linear utility, reward model),
    /// else `"cost"`.
    pub objective_sense: String,
    /// Upper bound: the worst case `Φ(π) = max_ξ f(λ_{π,ξ})` of the returned policy (for a
    /// reward objective: the worst-case reward, a lower bound on what the policy earns).
    pub worst_case: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lower_bound: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gap: Option<f64>,
    /// `π[s][a]`.
    pub policy: Vec<Vec<f64>>,
    /// The worst-case kernel for the policy, `p[s][a][s']`.
    pub kernel: Vec<Vec<Vec<f64>>>,
    /// Robust values `v[s]` (linear utility), in the model's sense.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub values: Option<Vec<f64>>,
    /// `λ[s][a]` under the worst-case kernel, in the problem's convention.
    pub occupancy: Vec<Vec<f64>>,
    pub iterations: usize,
    pub samples: u64,
    pub seconds: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// The problem file's sections and the solver settings used.
    pub settings: serde_json::Value,
    pub rrl_version: String,
}

/// `x[s*n + a]` as rows.
pub fn rows(x: &[f64], n: usize) -> Vec<Vec<f64>> {
    x.chunks(n.max(1)).map(<[f64]>::to_vec).collect()
}

/// A kernel as `p[s][a][s']`.
pub fn dense_kernel(k: &Kernel) -> Vec<Vec<Vec<f64>>> {
    let p = k.pattern();
    let (ns, na) = (p.n_states(), p.n_actions());
    let d = k.to_dense();
    (0..ns)
        .map(|s| {
            (0..na)
                .map(|a| d[(s * na + a) * ns..(s * na + a + 1) * ns].to_vec())
                .collect()
        })
        .collect()
}

/// Reads the `policy` field of any JSON (a result file or `{"policy": [[...]]}`), checking its
/// shape and that every row is a distribution.
pub fn read_policy(text: &str, mdp: &Mdp, file: &str) -> Result<Vec<f64>, String> {
    let v: serde_json::Value = serde_json::from_str(text).map_err(|e| format!("{file}: {e}"))?;
    let p = v
        .get("policy")
        .ok_or_else(|| format!("{file}: no \"policy\" field"))?;
    let rows: Vec<Vec<f64>> = serde_json::from_value(p.clone())
        .map_err(|e| format!("{file}: field policy: {e} (expected [s][a] numbers)"))?;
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
    Ok(rows
        .into_iter()
        .flat_map(|r| {
            let s: f64 = r.iter().sum();
            r.into_iter().map(move |x| x / s)
        })
        .collect())
}
