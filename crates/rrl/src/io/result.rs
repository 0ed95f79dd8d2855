//! Result files (JSON), documented in `docs/result-format.md`.

use serde::{Deserialize, Serialize};

use crate::model::Kernel;
use crate::problem::{Command, ObjectiveSense, ProblemSpec, Report, Settings, Status};

/// What `rrl solve`, `rrl evaluate` and `rrl certify` write: a [`Report`] with its problem.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Solution {
    /// How the run ended.
    pub status: Status,
    /// One line for people.
    pub message: String,
    /// `solve`, `evaluate` or `certify`.
    pub command: Command,
    /// The algorithm that ran.
    pub algorithm: String,
    /// The objective the solver reports: for a linear utility `ρᵀv` in the model's sense;
    /// otherwise `f(λ)` as minimized.
    pub objective: f64,
    /// `"reward"` when the objective and bounds are rewards (linear utility, reward model),
    /// `"cost"` otherwise (`"constraint"` when no feasible start was found).
    pub objective_sense: ObjectiveSense,
    /// Upper bound: the worst case `Φ(π) = max_ξ f(λ_{π,ξ})` of the returned policy (for a
    /// reward objective: the worst-case reward, a lower bound on what the policy earns).
    pub worst_case: f64,
    /// The certificate's lower bound, when certified.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lower_bound: Option<f64>,
    /// The certificate's gap, when certified.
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
    /// Iterations the solver ran.
    pub iterations: usize,
    /// Transitions sampled.
    pub samples: u64,
    /// Seconds the solver ran.
    pub seconds: f64,
    /// The seed of the random streams, where one was used.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    /// The problem (as problem-file tables) and the solver or evaluation settings used.
    pub settings: serde_json::Value,
    /// The rrl version that wrote the file.
    pub rrl_version: String,
}

impl Solution {
    /// The result document of a report on `spec`, its kernel sparse, or dense
    /// (`p[s][a][s']`) when `dense_kernel` (refused above [`DENSE_KERNEL_LIMIT`] entries).
    pub fn from_report(r: &Report, spec: &ProblemSpec, dense_kernel: bool) -> Result<Self, String> {
        let na = r.kernel.pattern().n_actions();
        let mut settings = serde_json::json!({ "problem": super::problem::to_table(spec) });
        match &r.settings {
            Settings::Solver(a) => {
                // The algorithm's own settings, without the enum's tag.
                let v = serde_json::to_value(a).unwrap_or_default();
                let inner = v
                    .as_object()
                    .and_then(|m| m.values().next().cloned())
                    .unwrap_or(v);
                settings["solver"] = inner;
            }
            Settings::Evaluation(s) => {
                settings["evaluation"] = serde_json::to_value(s).unwrap_or_default();
            }
            Settings::None => {}
        }
        let kernel = ResultKernel::sparse(&r.kernel);
        let kernel = if dense_kernel {
            kernel.to_dense(r.kernel.pattern().n_states())?
        } else {
            kernel
        };
        Ok(Solution {
            status: r.status,
            message: r.message.clone(),
            command: r.command,
            algorithm: r.algorithm.clone(),
            objective: r.objective,
            objective_sense: r.objective_sense,
            worst_case: r.worst_case,
            lower_bound: r.certificate.map(|c| c.lower_bound),
            gap: r.certificate.map(|c| c.gap),
            policy: rows(&r.policy, na),
            kernel,
            values: r.values.clone(),
            occupancy: rows(&r.occupancy, na),
            iterations: r.iterations,
            samples: r.samples,
            seconds: r.seconds,
            seed: r.seed,
            settings,
            rrl_version: crate::VERSION.into(),
        })
    }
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
    /// Per `(s, a)` the next states with positive probability and their probabilities.
    Sparse {
        /// Always `"sparse"`.
        format: String,
        /// `next[s][a]`: the next states.
        next: Vec<Vec<Vec<u32>>>,
        /// `p[s][a]`: their probabilities.
        p: Vec<Vec<Vec<f64>>>,
    },
    /// `p[s][a][s']`, on request.
    Dense(Vec<Vec<Vec<f64>>>),
    #[serde(skip_deserializing)]
    /// A kernel computed by this run, written in the sparse form.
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
