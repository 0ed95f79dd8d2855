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

/// A JSON formatter that breaks lines between the top-level object's entries only: each
/// top-level value on one line, compact (a 100,000-state kernel is not four million lines).
#[derive(Default)]
pub struct TopLevelLines {
    depth: usize,
}

impl serde_json::ser::Formatter for TopLevelLines {
    fn begin_object<W: ?Sized + std::io::Write>(&mut self, w: &mut W) -> std::io::Result<()> {
        self.depth += 1;
        w.write_all(b"{")
    }
    fn end_object<W: ?Sized + std::io::Write>(&mut self, w: &mut W) -> std::io::Result<()> {
        self.depth -= 1;
        if self.depth == 0 {
            w.write_all(b"\n}")
        } else {
            w.write_all(b"}")
        }
    }
    fn begin_object_key<W: ?Sized + std::io::Write>(
        &mut self,
        w: &mut W,
        first: bool,
    ) -> std::io::Result<()> {
        match (first, self.depth) {
            (true, 1) => w.write_all(b"\n  "),
            (false, 1) => w.write_all(b",\n  "),
            (true, _) => Ok(()),
            (false, _) => w.write_all(b", "),
        }
    }
    fn begin_object_value<W: ?Sized + std::io::Write>(&mut self, w: &mut W) -> std::io::Result<()> {
        w.write_all(b": ")
    }
}

/// Writes one long array of a result document.
type Fill<'s> = Box<dyn Fn(&mut dyn std::io::Write) -> std::io::Result<()> + 's>;

/// States per task when the long arrays of a result are rendered.
const RENDER_STATES: usize = 256;

/// Writes a JSON array of `n` elements, `element(i, buf)` appending element `i`'s JSON to
/// `buf`. Runs of [`RENDER_STATES`] elements are rendered in parallel, a few runs at a time (a
/// bounded buffer), the next group while this thread writes the last one out, in order: the
/// bytes do not depend on the thread count.
fn write_array<W: std::io::Write + ?Sized>(
    w: &mut W,
    n: usize,
    element: impl Fn(usize, &mut Vec<u8>) -> std::io::Result<()> + Sync,
) -> std::io::Result<()> {
    use rayon::prelude::*;
    w.write_all(b"[")?;
    let runs: Vec<std::ops::Range<usize>> = (0..n)
        .step_by(RENDER_STATES)
        .map(|a| a..(a + RENDER_STATES).min(n))
        .collect();
    let render = |r: &std::ops::Range<usize>| -> std::io::Result<Vec<u8>> {
        let mut buf = Vec::new();
        for i in r.clone() {
            if i > 0 {
                buf.push(b',');
            }
            element(i, &mut buf)?;
        }
        Ok(buf)
    };
    let render_group = |group: &[std::ops::Range<usize>]| -> Vec<std::io::Result<Vec<u8>>> {
        if group.len() > 1 {
            group.par_iter().map(render).collect()
        } else {
            group.iter().map(render).collect()
        }
    };
    let mut write_group = |parts: Vec<std::io::Result<Vec<u8>>>| -> std::io::Result<()> {
        for part in parts {
            w.write_all(&part?)?;
        }
        Ok(())
    };
    let mut groups = runs.chunks(2 * rayon::current_num_threads().max(1));
    let mut ready = groups.next().map(render_group);
    for group in groups {
        let parts = ready.take().expect("rendered");
        let mut next = None;
        let written = rayon::in_place_scope(|sc| {
            sc.spawn(|_| next = Some(render_group(group)));
            write_group(parts)
        });
        written?;
        ready = next;
    }
    if let Some(parts) = ready {
        write_group(parts)?;
    }
    w.write_all(b"]")
}

/// Appends `x`'s compact JSON to `buf` (serde_json's own number text).
fn json_into<T: Serialize + ?Sized>(buf: &mut Vec<u8>, x: &T) -> std::io::Result<()> {
    serde_json::to_writer(buf, x).map_err(std::io::Error::other)
}

impl Solution {
    /// Writes the result document as [`serde_json`] would with [`TopLevelLines`] (the same
    /// bytes), followed by a newline: the short entries through serde, the long arrays
    /// (policy, kernel, values, occupancy) rendered a run of states per task in parallel and
    /// streamed out in order, never the whole text in memory.
    pub fn write_json(&self, w: &mut dyn std::io::Write) -> std::io::Result<()> {
        // The document with empty long arrays; each `[]` is then replaced by its array.
        let skeleton = Solution {
            status: self.status,
            message: self.message.clone(),
            command: self.command,
            algorithm: self.algorithm.clone(),
            objective: self.objective,
            objective_sense: self.objective_sense,
            worst_case: self.worst_case,
            lower_bound: self.lower_bound,
            gap: self.gap,
            policy: Vec::new(),
            kernel: match &self.kernel {
                ResultKernel::Dense(_) => ResultKernel::Dense(Vec::new()),
                _ => ResultKernel::Sparse {
                    format: "sparse".into(),
                    next: Vec::new(),
                    p: Vec::new(),
                },
            },
            values: self.values.as_ref().map(|_| Vec::new()),
            occupancy: Vec::new(),
            iterations: self.iterations,
            samples: self.samples,
            seconds: self.seconds,
            seed: self.seed,
            settings: self.settings.clone(),
            rrl_version: self.rrl_version.clone(),
        };
        let mut text = Vec::new();
        let mut ser = serde_json::Serializer::with_formatter(&mut text, TopLevelLines::default());
        skeleton
            .serialize(&mut ser)
            .map_err(std::io::Error::other)?;
        let text = String::from_utf8(text).map_err(std::io::Error::other)?;
        fn rows(x: &[Vec<f64>]) -> Fill<'_> {
            Box::new(move |w: &mut dyn std::io::Write| {
                write_array(w, x.len(), |s, b| json_into(b, &x[s]))
            })
        }
        // Top-level keys start lines, and no string holds a raw line break: each marker is
        // found once, in the order of the fields.
        let mut fills: Vec<(&str, Fill<'_>)> = vec![("\n  \"policy\": ", rows(&self.policy))];
        match &self.kernel {
            ResultKernel::Computed(SparseKernel(k)) => {
                let n = k.pattern().n_states();
                for (marker, cols) in [("\"next\": ", true), ("\"p\": ", false)] {
                    let lists = Lists { k, cols };
                    fills.push((
                        marker,
                        Box::new(move |w: &mut dyn std::io::Write| {
                            write_array(w, n, |s, b| json_into(b, &lists.state(s)))
                        }),
                    ));
                }
            }
            ResultKernel::Sparse { next, p, .. } => {
                fills.push((
                    "\"next\": ",
                    Box::new(move |w: &mut dyn std::io::Write| {
                        write_array(w, next.len(), |s, b| json_into(b, &next[s]))
                    }),
                ));
                fills.push((
                    "\"p\": ",
                    Box::new(move |w: &mut dyn std::io::Write| {
                        write_array(w, p.len(), |s, b| json_into(b, &p[s]))
                    }),
                ));
            }
            ResultKernel::Dense(d) => fills.push((
                "\n  \"kernel\": ",
                Box::new(move |w: &mut dyn std::io::Write| {
                    write_array(w, d.len(), |s, b| json_into(b, &d[s]))
                }),
            )),
        }
        if let Some(v) = &self.values {
            fills.push((
                "\n  \"values\": ",
                Box::new(move |w: &mut dyn std::io::Write| {
                    write_array(w, v.len(), |s, b| json_into(b, &v[s]))
                }),
            ));
        }
        fills.push(("\n  \"occupancy\": ", rows(&self.occupancy)));
        let mut at = 0;
        for (marker, fill) in fills {
            let found = text[at..]
                .find(&format!("{marker}[]"))
                .map(|i| at + i + marker.len())
                .ok_or_else(|| std::io::Error::other(format!("no {marker:?} in the result")))?;
            w.write_all(&text.as_bytes()[at..found])?;
            fill(w)?;
            at = found + 2;
        }
        w.write_all(&text.as_bytes()[at..])?;
        w.write_all(b"\n")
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

/// The lists of one state: `next[s][a]` or `p[s][a]` for every action.
struct StateLists<'a>(&'a Kernel, usize, bool);

/// The list of one row `(s, a)`.
struct RowList<'a>(&'a Kernel, usize, bool);

impl Serialize for RowList<'_> {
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

impl Serialize for StateLists<'_> {
    fn serialize<S: serde::Serializer>(&self, ser: S) -> Result<S::Ok, S::Error> {
        let na = self.0.pattern().n_actions();
        ser.collect_seq((0..na).map(|a| RowList(self.0, self.1 * na + a, self.2)))
    }
}

impl<'a> Lists<'a> {
    fn state(&self, s: usize) -> StateLists<'a> {
        StateLists(self.k, s, self.cols)
    }
}

impl Serialize for Lists<'_> {
    fn serialize<S: serde::Serializer>(&self, ser: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeSeq;
        let ns = self.k.pattern().n_states();
        let mut seq = ser.serialize_seq(Some(ns))?;
        for s in 0..ns {
            seq.serialize_element(&self.state(s))?;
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

#[cfg(test)]
mod tests {
    use super::*;

    /// What serde writes for a solution: the reference for [`Solution::write_json`].
    fn by_serde(s: &Solution) -> Vec<u8> {
        let mut out = Vec::new();
        let mut ser = serde_json::Serializer::with_formatter(&mut out, TopLevelLines::default());
        s.serialize(&mut ser).unwrap();
        out.push(b'\n');
        out
    }

    fn solution(ns: usize, kernel: ResultKernel, values: bool) -> Solution {
        let na = 3;
        let row =
            |s: usize| -> Vec<f64> { (0..na).map(|a| 1.0 / (s * na + a + 7) as f64).collect() };
        let mut occupancy: Vec<Vec<f64>> = (0..ns).map(row).collect();
        occupancy[ns / 2][1] = f64::NAN;
        Solution {
            status: Status::Converged,
            message: "a \"next\": [] and\n  \"policy\": [] in a message".into(),
            command: Command::Certify,
            algorithm: "robust-policy-evaluation".into(),
            objective: 1.5,
            objective_sense: ObjectiveSense::Reward,
            worst_case: -0.25,
            lower_bound: Some(-0.5),
            gap: Some(0.25),
            policy: (0..ns).map(|s| row(s + 1)).collect(),
            kernel,
            values: values.then(|| (0..ns).map(|s| (s as f64).sqrt() - 3.0).collect()),
            occupancy,
            iterations: 3,
            samples: 12,
            seconds: 0.125,
            seed: Some(9),
            settings: serde_json::json!({"problem": {"mdp": {"source": "\n  \"occupancy\": []"}}}),
            rrl_version: crate::VERSION.into(),
        }
    }

    /// The parallel writer gives serde's bytes: sparse kernels (computed, with zero entries to
    /// leave out, and as read back from a file), dense ones, with and without values, a NaN
    /// (`null`), markers inside strings, one state and several groups of runs (dense kernels
    /// small only), on one thread and on three.
    #[test]
    fn write_json_writes_what_serde_writes() {
        for ns in [1, 2, 5 * RENDER_STATES + 17] {
            let mdp = crate::model::generators::garnet(ns, 3, ns.min(4), 0.9, 5);
            let mut zeros = mdp.kernel().clone();
            for (k, v) in zeros.values_mut().iter_mut().enumerate() {
                if k % 5 == 0 {
                    *v = 0.0;
                }
            }
            let computed = ResultKernel::sparse(&zeros);
            let read_back: ResultKernel =
                serde_json::from_slice(&serde_json::to_vec(&computed).unwrap()).unwrap();
            assert!(matches!(read_back, ResultKernel::Sparse { .. }));
            let mut kernels = vec![
                (computed.clone(), true),
                (computed, false),
                (read_back, true),
            ];
            if ns < 100 {
                kernels.push((ResultKernel::Dense(dense_kernel(mdp.kernel())), false));
            }
            for (kernel, values) in kernels {
                let s = solution(ns, kernel, values);
                let want = by_serde(&s);
                for threads in [1, 3] {
                    let pool = rayon::ThreadPoolBuilder::new()
                        .num_threads(threads)
                        .build()
                        .unwrap();
                    let mut got = Vec::new();
                    pool.install(|| s.write_json(&mut got)).unwrap();
                    assert!(
                        got == want,
                        "{ns} states, {threads} threads: {}",
                        String::from_utf8_lossy(&got[..got.len().min(400)])
                    );
                }
            }
        }
    }
}
