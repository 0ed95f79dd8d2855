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
    /// The worst-case kernel for the policy: sparse (the default) or `p[s][a][s']`.
    pub kernel: ResultKernel,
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

/// Refused above this many entries (`S·A·S`): the dense kernel form (`--dense-kernel`).
pub const DENSE_KERNEL_LIMIT: usize = 50_000_000;

/// A kernel in a result file: sparse (per `(s, a)` the next states with positive
/// probability and their probabilities: `next[s][a]`, `p[s][a]`), or dense `p[s][a][s']` on
/// request. The sparse form grows with the model, the dense one with `S²A`. A kernel this run
/// computed is kept as it is ([`ResultKernel::Computed`]) and written in the sparse form
/// straight from its pattern, without a copy in nested lists.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum ResultKernel {
    Sparse {
        /// Always `"sparse"`.
        format: String,
        next: Vec<Vec<Vec<u32>>>,
        p: Vec<Vec<Vec<f64>>>,
    },
    Dense(Vec<Vec<Vec<f64>>>),
    #[serde(skip_deserializing)]
    Computed(SparseKernel),
}

/// A computed kernel, serialized as the sparse form (entries with positive probability).
#[derive(Clone, Debug)]
pub struct SparseKernel(pub Kernel);

impl PartialEq for SparseKernel {
    fn eq(&self, other: &Self) -> bool {
        let (a, b) = (self.0.pattern(), other.0.pattern());
        a.n_states() == b.n_states()
            && a.n_actions() == b.n_actions()
            && a.row_ptr() == b.row_ptr()
            && a.cols() == b.cols()
            && self.0.values() == other.0.values()
    }
}

/// The lists `next[s][a]` (`true`) or `p[s][a]` of a kernel's positive entries.
struct Lists<'a> {
    k: &'a Kernel,
    cols: bool,
}

impl Serialize for Lists<'_> {
    fn serialize<S: serde::Serializer>(&self, ser: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeSeq;
        struct Row<'a>(&'a Kernel, usize, bool);
        impl Serialize for Row<'_> {
            fn serialize<S: serde::Serializer>(&self, ser: S) -> Result<S::Ok, S::Error> {
                let (pat, v) = (self.0.pattern(), self.0.values());
                let r = pat.row_ptr()[self.1]..pat.row_ptr()[self.1 + 1];
                let keep = r.filter(|&j| v[j] > 0.0);
                if self.2 {
                    ser.collect_seq(keep.map(|j| pat.cols()[j]))
                } else {
                    ser.collect_seq(keep.map(|j| v[j]))
                }
            }
        }
        struct State<'a>(&'a Kernel, usize, bool);
        impl Serialize for State<'_> {
            fn serialize<S: serde::Serializer>(&self, ser: S) -> Result<S::Ok, S::Error> {
                let na = self.0.pattern().n_actions();
                ser.collect_seq((0..na).map(|a| Row(self.0, self.1 * na + a, self.2)))
            }
        }
        let ns = self.k.pattern().n_states();
        let mut seq = ser.serialize_seq(Some(ns))?;
        for s in 0..ns {
            seq.serialize_element(&State(self.k, s, self.cols))?;
        }
        seq.end()
    }
}

impl Serialize for SparseKernel {
    fn serialize<S: serde::Serializer>(&self, ser: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeStruct;
        let mut st = ser.serialize_struct("Sparse", 3)?;
        st.serialize_field("format", "sparse")?;
        st.serialize_field(
            "next",
            &Lists {
                k: &self.0,
                cols: true,
            },
        )?;
        st.serialize_field(
            "p",
            &Lists {
                k: &self.0,
                cols: false,
            },
        )?;
        st.end()
    }
}

impl ResultKernel {
    /// `k` for a result file (written in the sparse form: entries with positive probability).
    pub fn sparse(k: &Kernel) -> Self {
        ResultKernel::Computed(SparseKernel(k.clone()))
    }
    /// The kernel's values over pattern `p` (0 where the result has no entry).
    pub fn on_pattern(&self, pat: &crate::model::Pattern) -> Vec<f64> {
        let (ns, na) = (pat.n_states(), pat.n_actions());
        let mut out = vec![0.0; pat.nnz()];
        for s in 0..ns {
            for a in 0..na {
                match self {
                    ResultKernel::Sparse { next, p, .. } => {
                        for (&t, &v) in next[s][a].iter().zip(&p[s][a]) {
                            if let Some(j) = pat.find(s, a, t as usize) {
                                out[j] = v;
                            }
                        }
                    }
                    ResultKernel::Dense(d) => {
                        for j in pat.row(s, a) {
                            out[j] = d[s][a][pat.cols()[j] as usize];
                        }
                    }
                    ResultKernel::Computed(SparseKernel(k)) => {
                        let (kp, v) = (k.pattern(), k.values());
                        for i in kp.row(s, a) {
                            if v[i] > 0.0 {
                                if let Some(j) = pat.find(s, a, kp.cols()[i] as usize) {
                                    out[j] = v[i];
                                }
                            }
                        }
                    }
                }
            }
        }
        out
    }
    /// The same kernel in dense form, refused above [`DENSE_KERNEL_LIMIT`] entries.
    pub fn to_dense(&self, n_states: usize) -> Result<Self, String> {
        match self {
            ResultKernel::Dense(_) => Ok(self.clone()),
            ResultKernel::Sparse { next, p, .. } => {
                let na = next.first().map_or(0, Vec::len);
                check_dense_size(n_states, na)?;
                let mut d = vec![vec![vec![0.0; n_states]; na]; n_states];
                for s in 0..n_states {
                    for a in 0..na {
                        for (&t, &v) in next[s][a].iter().zip(&p[s][a]) {
                            d[s][a][t as usize] += v;
                        }
                    }
                }
                Ok(ResultKernel::Dense(d))
            }
            ResultKernel::Computed(SparseKernel(k)) => {
                check_dense_size(n_states, k.pattern().n_actions())?;
                Ok(ResultKernel::Dense(dense_kernel(k)))
            }
        }
    }
}

/// Refuses a dense kernel of more than [`DENSE_KERNEL_LIMIT`] entries.
fn check_dense_size(ns: usize, na: usize) -> Result<(), String> {
    let size = ns.saturating_mul(na).saturating_mul(ns);
    if size > DENSE_KERNEL_LIMIT {
        return Err(format!(
            "a dense kernel would have {ns}×{na}×{ns} = {size} entries, more than {DENSE_KERNEL_LIMIT}; use the sparse form (drop --dense-kernel)"
        ));
    }
    Ok(())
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
    // Only the policy is kept: the other fields (a result's kernel may be 100 MB) are skipped
    // as they are read, never built.
    #[derive(serde::Deserialize)]
    struct PolicyField {
        policy: Option<serde_json::Value>,
    }
    let v: PolicyField = serde_json::from_str(text).map_err(|e| format!("{file}: {e}"))?;
    let p = v
        .policy
        .ok_or_else(|| format!("{file}: no \"policy\" field"))?;
    let rows: Vec<Vec<f64>> = serde_json::from_value(p)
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
