//! `rrl._rrl`: the native half of the `rrl` Python package (the Python half, in `python/rrl`,
//! builds problem specifications and wraps results).
//!
//! Everything here converts: numpy arrays to models, specification text to
//! [`rrl::problem::ProblemSpec`], [`rrl::problem::Report`]s to dicts of numpy arrays, and a
//! Python object with `value` and `gradient` to a [`rrl::utility::Utility`]. Solves run with
//! the GIL released on a worker thread while the calling thread watches for Ctrl-C.

mod plot;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use numpy::{IntoPyArray, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::{PyKeyboardInterrupt, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use rrl::model::{DenseCost, Mdp, Sense};
use rrl::problem::{
    Built, History, IterRecord, Limits, Observer, ProblemSpec, Report, RunError, Status,
};
use rrl::utility::{Shape, Utility, UtilityError};

pyo3::create_exception!(_rrl, InputError, PyValueError, "Bad input: a problem, model or policy that cannot be used (the message names the file or field, the key and the value).");
pyo3::create_exception!(
    _rrl,
    SolverError,
    pyo3::exceptions::PyRuntimeError,
    "A run that failed outside a solver's iterations (a linear solve, a certificate)."
);

fn input_error(e: impl std::fmt::Display) -> PyErr {
    InputError::new_err(e.to_string())
}

fn run_error(e: RunError) -> PyErr {
    match e {
        RunError::Problem(p) => input_error(p),
        RunError::Solve(rrl::solve::SolveError::Setting { .. }) => input_error(e),
        other => SolverError::new_err(other.to_string()),
    }
}

/// A float64 numpy array (any layout) as a flat C-order vector with its shape. numpy first
/// makes it C-contiguous and aligned (a copy only where it is not: an unaligned view, which
/// Dask's scatter makes, must never reach a Rust slice).
fn array(a: &Bound<'_, PyAny>, what: &str) -> PyResult<(Vec<usize>, Vec<f64>)> {
    let np = a.py().import("numpy")?;
    let arr = np
        .getattr("require")?
        .call1((a, "float64", ["C", "A"]))
        .map_err(|e| input_error(format!("{what}: not an array of numbers ({e})")))?;
    let arr: PyReadonlyArrayDyn<'_, f64> = arr.extract()?;
    let shape = arr.shape().to_vec();
    let data = arr
        .as_slice()
        .map(<[f64]>::to_vec)
        .unwrap_or_else(|_| arr.as_array().iter().copied().collect());
    Ok((shape, data))
}

/// A tabular MDP.
#[pyclass(module = "rrl._rrl", frozen)]
#[derive(Clone)]
pub struct Model {
    mdp: Mdp,
}

#[pymethods]
impl Model {
    /// From dense arrays: `P` shaped (S, A, S), costs or rewards shaped (S, A) or (S, A, S)
    /// (on the transitions), `sense` "cost" or "reward", an initial distribution (default
    /// uniform) and an availability mask (S, A).
    #[staticmethod]
    #[pyo3(signature = (p, costs, sense, gamma, initial=None, available=None))]
    fn dense(
        p: &Bound<'_, PyAny>,
        costs: &Bound<'_, PyAny>,
        sense: &str,
        gamma: f64,
        initial: Option<&Bound<'_, PyAny>>,
        available: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<Self> {
        let (ps, pv) = array(p, "P")?;
        if ps.len() != 3 || ps[0] != ps[2] {
            return Err(input_error(format!("P: shape {ps:?} is not (S, A, S)")));
        }
        let (ns, na) = (ps[0], ps[1]);
        let (cs, cv) = array(costs, if sense == "reward" { "reward" } else { "cost" })?;
        let cost = if cs == [ns, na] {
            DenseCost::PerPair(&cv)
        } else if cs == [ns, na, ns] {
            DenseCost::PerTransition(&cv)
        } else {
            return Err(input_error(format!(
                "{sense}: shape {cs:?}, expected ({ns}, {na}) or ({ns}, {na}, {ns})"
            )));
        };
        let sense = match sense {
            "cost" => Sense::Cost,
            "reward" => Sense::Reward,
            other => return Err(input_error(format!("sense {other:?}: use cost or reward"))),
        };
        let rho = match initial {
            None => vec![1.0 / ns as f64; ns],
            Some(i) => {
                let (is, iv) = array(i, "initial")?;
                if is != [ns] {
                    return Err(input_error(format!(
                        "initial: shape {is:?}, expected ({ns},)"
                    )));
                }
                iv
            }
        };
        let mask = match available {
            None => None,
            Some(m) => {
                let (ms, mv) = array(m, "available")?;
                if ms != [ns, na] {
                    return Err(input_error(format!(
                        "available: shape {ms:?}, expected ({ns}, {na})"
                    )));
                }
                Some(mv.iter().map(|&x| x != 0.0).collect::<Vec<bool>>())
            }
        };
        let mdp = Mdp::from_arrays(ns, na, gamma, rho, &pv, cost, mask.as_deref(), sense)
            .map_err(input_error)?;
        Ok(Model { mdp })
    }

    /// From a list of transitions: `rows` shaped (K, 5), each `(s, a, s', p, c)` with `c` the
    /// cost or reward on that transition (rows for the same `(s, a, s')` add up, as in CRAAM
    /// files; a pair without rows is an action its state does not offer). No dense array is
    /// built.
    #[staticmethod]
    #[pyo3(signature = (rows, n_states, n_actions, sense, gamma, initial=None))]
    fn sparse(
        rows: &Bound<'_, PyAny>,
        n_states: usize,
        n_actions: usize,
        sense: &str,
        gamma: f64,
        initial: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<Self> {
        let (shape, data) = array(rows, "rows")?;
        if shape.len() != 2 || shape[1] != 5 {
            return Err(input_error(format!(
                "rows: shape {shape:?}, expected (K, 5): s, a, s', p, cost"
            )));
        }
        let sense = match sense {
            "cost" => Sense::Cost,
            "reward" => Sense::Reward,
            other => return Err(input_error(format!("sense {other:?}: use cost or reward"))),
        };
        let index = |x: f64, what: &str, k: usize| -> PyResult<usize> {
            if x >= 0.0 && x.fract() == 0.0 && x < 4_294_967_296.0 {
                Ok(x as usize)
            } else {
                Err(input_error(format!(
                    "rows: row {k}: {what} {x} is not an index"
                )))
            }
        };
        let mut b = rrl::model::MdpBuilder::new(n_states, n_actions, sense).gamma(gamma);
        if let Some(i) = initial {
            b = b.initial(array(i, "initial")?.1);
        }
        b.reserve(shape[0]);
        for (k, r) in data.chunks(5).enumerate() {
            let (s, a, t) = (
                index(r[0], "state", k)?,
                index(r[1], "action", k)?,
                index(r[2], "next state", k)?,
            );
            b.add_transition_with_cost(s, a, t, r[3], r[4]);
        }
        Ok(Model {
            mdp: b.build().map_err(input_error)?,
        })
    }

    /// A model from an `[mdp]` table given as JSON (`{"source": "river-swim", "gamma": 0.9}`;
    /// any source of a problem file).
    #[staticmethod]
    fn from_source(mdp_json: &str) -> PyResult<Self> {
        let spec = spec_from_json(&format!("{{\"mdp\": {mdp_json}}}"), None)?;
        Ok(Model {
            mdp: spec.build_model().map_err(input_error)?,
        })
    }

    /// Number of states.
    #[getter]
    fn n_states(&self) -> usize {
        self.mdp.n_states()
    }
    /// Number of actions.
    #[getter]
    fn n_actions(&self) -> usize {
        self.mdp.n_actions()
    }
    /// Discount factor.
    #[getter]
    fn gamma(&self) -> f64 {
        self.mdp.gamma()
    }
    /// "cost" or "reward".
    #[getter]
    fn sense(&self) -> &'static str {
        match self.mdp.sense() {
            Sense::Cost => "cost",
            Sense::Reward => "reward",
        }
    }
    /// The initial distribution, shape (S,).
    #[getter]
    fn initial<'py>(&self, py: Python<'py>) -> Bound<'py, PyAny> {
        self.mdp.initial().to_vec().into_pyarray(py).into_any()
    }
    /// Dense arrays in the model's sense: `(P (S, A, S), costs (S, A) or (S, A, S), mask or
    /// None)`.
    fn to_dense<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let (ns, na) = (self.mdp.n_states(), self.mdp.n_actions());
        let (p, c, mask) = self.mdp.to_dense_arrays();
        let c_shape: Vec<usize> = if c.len() == ns * na {
            vec![ns, na]
        } else {
            vec![ns, na, ns]
        };
        let p = p.into_pyarray(py).reshape(vec![ns, na, ns])?;
        let c = c.into_pyarray(py).reshape(c_shape)?;
        let m: Option<Bound<'py, PyAny>> = match mask {
            Some(m) => Some(
                m.into_iter()
                    .map(|b| f64::from(u8::from(b)))
                    .collect::<Vec<f64>>()
                    .into_pyarray(py)
                    .reshape(vec![ns, na])?
                    .into_any(),
            ),
            None => None,
        };
        Ok((p, c, m).into_pyobject(py)?.into_any())
    }
}

/// A Python object with `value(lam)` and `gradient(lam)` (numpy (S, A) arrays in and out) as a
/// utility of the occupancy measure.
struct PyUtility {
    obj: Py<PyAny>,
    convex: bool,
}

impl PyUtility {
    fn call(&self, method: &str, shape: Shape, lambda: &[f64]) -> Result<Vec<f64>, UtilityError> {
        let invalid = |message: String| UtilityError::Invalid {
            utility: "python",
            message,
        };
        Python::attach(|py| {
            let lam = lambda
                .to_vec()
                .into_pyarray(py)
                .reshape(vec![shape.n_states, shape.n_actions])
                .map_err(|e| invalid(e.to_string()))?;
            let out = self
                .obj
                .bind(py)
                .call_method1(method, (lam,))
                .map_err(|e| invalid(format!("{method}() raised {e}")))?;
            let np = py.import("numpy").map_err(|e| invalid(e.to_string()))?;
            let flat = np
                .getattr("ravel")
                .and_then(|f| f.call1((np.getattr("asarray")?.call1((out, "float64"))?,)))
                .map_err(|e| invalid(format!("{method}() did not return numbers: {e}")))?;
            let v: Vec<f64> = flat
                .extract::<PyReadonlyArrayDyn<'_, f64>>()
                .map_err(|e| invalid(e.to_string()))?
                .as_array()
                .iter()
                .copied()
                .collect();
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(invalid(format!(
                    "{method}() returned {} at entry {i}",
                    v[i]
                )));
            }
            Ok(v)
        })
    }
}

impl Utility for PyUtility {
    fn name(&self) -> &'static str {
        "python"
    }
    fn value(&self, shape: Shape, lambda: &[f64]) -> Result<f64, UtilityError> {
        let v = self.call("value", shape, lambda)?;
        match v.as_slice() {
            [x] => Ok(*x),
            _ => Err(UtilityError::Invalid {
                utility: "python",
                message: format!("value() returned {} numbers, not one", v.len()),
            }),
        }
    }
    fn pseudo_cost(
        &self,
        shape: Shape,
        lambda: &[f64],
        out: &mut [f64],
    ) -> Result<(), UtilityError> {
        let g = self.call("gradient", shape, lambda)?;
        if g.len() != out.len() {
            return Err(UtilityError::Invalid {
                utility: "python",
                message: format!(
                    "gradient() returned {} numbers, expected {} (shape ({}, {}))",
                    g.len(),
                    out.len(),
                    shape.n_states,
                    shape.n_actions
                ),
            });
        }
        out.copy_from_slice(&g);
        Ok(())
    }
    fn is_convex(&self) -> bool {
        self.convex
    }
}

/// A problem specification from its JSON (the tables of a problem file), with a
/// placeholder `[mdp]` when the model is given as it is.
fn spec_from_json(json: &str, origin: Option<&str>) -> PyResult<ProblemSpec> {
    let value: serde_json::Value =
        serde_json::from_str(json).map_err(|e| input_error(format!("problem: {e}")))?;
    let table: toml::Value =
        serde_json::from_value(value.clone()).map_err(|e| input_error(format!("problem: {e}")))?;
    let text = toml::to_string(&table).map_err(|e| input_error(format!("problem: {e}")))?;
    rrl::io::problem::from_toml(&text, origin.unwrap_or("problem")).map_err(input_error)
}

/// A problem: a specification with, optionally, a model given as it is and a Python
/// utility.
#[pyclass(module = "rrl._rrl", frozen)]
pub struct Problem {
    spec: ProblemSpec,
    model: Option<Mdp>,
    utility: Option<(Py<PyAny>, bool)>,
}

impl Problem {
    fn built(&self, py: Python<'_>) -> PyResult<Built> {
        let mdp = match &self.model {
            Some(m) => m.clone(),
            None => self.spec.build_model().map_err(input_error)?,
        };
        // What the command line prints as a note (a set far larger than its model), before
        // the set is built.
        if let Some(note) = self.spec.note_for(&mdp) {
            py.import("warnings")?.call_method1(
                "warn",
                (note, py.get_type::<pyo3::exceptions::PyUserWarning>()),
            )?;
        }
        let mut b = self.spec.build_on(mdp).map_err(input_error)?;
        if let Some((obj, convex)) = &self.utility {
            b.utility = Arc::new(PyUtility {
                obj: obj.clone_ref(py),
                convex: *convex,
            });
        }
        Ok(b)
    }
}

/// Calls `callback(record_dict)` for the records the driver shows it (every `every`-th).
struct Callback {
    f: Py<PyAny>,
    error: Option<PyErr>,
}

impl Observer for Callback {
    fn observe(&mut self, r: &IterRecord) {
        if self.error.is_some() {
            return;
        }
        Python::attach(|py| {
            let d = record_dict(py, r).and_then(|d| self.f.bind(py).call1((d,)).map(drop));
            if let Err(e) = d {
                self.error = Some(e);
            }
        });
    }
}

fn record_dict<'py>(py: Python<'py>, r: &IterRecord) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("phase", r.phase)?;
    d.set_item("iteration", r.iteration)?;
    d.set_item("objective", r.objective)?;
    d.set_item("grad_map_theta", r.grad_map_theta)?;
    d.set_item("grad_map_xi", r.grad_map_xi)?;
    d.set_item("residual", r.residual)?;
    d.set_item("samples", r.samples)?;
    d.set_item("seconds", r.seconds)?;
    Ok(d)
}

/// Runs `work` with the GIL released on a worker thread; the calling thread checks for
/// signals every 50 ms and, on Ctrl-C, sets `cancel` (the solver stops at its next
/// iteration) and raises `KeyboardInterrupt` once the worker has ended.
fn interruptible<T: Send>(
    py: Python<'_>,
    cancel: &Arc<AtomicBool>,
    work: impl FnOnce() -> T + Send,
) -> PyResult<T> {
    std::thread::scope(|scope| {
        let (done_tx, done_rx) = std::sync::mpsc::channel::<()>();
        let handle = scope.spawn(move || {
            let out = work();
            let _ = done_tx.send(());
            out
        });
        let done_rx = std::sync::Mutex::new(done_rx);
        let mut interrupted: Option<PyErr> = None;
        loop {
            // Wakes as soon as the worker ends, or every 50 ms to look for Ctrl-C.
            let done = py.detach(|| {
                let rx = done_rx.lock().unwrap_or_else(|e| e.into_inner());
                !matches!(
                    rx.recv_timeout(Duration::from_millis(50)),
                    Err(std::sync::mpsc::RecvTimeoutError::Timeout)
                )
            });
            if done {
                break;
            }
            if interrupted.is_none() {
                if let Err(e) = py.check_signals() {
                    cancel.store(true, Ordering::Relaxed);
                    interrupted = Some(e);
                }
            }
        }
        let out = py
            .detach(|| handle.join())
            .map_err(|_| SolverError::new_err("the solve panicked"))?;
        match interrupted {
            Some(e) => Err(e),
            None => Ok(out),
        }
    })
}

/// A report kept on the Rust side for what is costly to convert (the result document).
#[pyclass(module = "rrl._rrl", frozen)]
pub struct ReportHandle {
    report: Report,
    spec: ProblemSpec,
}

#[pymethods]
impl ReportHandle {
    /// The result document (docs/result-format.md) as JSON text; `dense_kernel` writes the
    /// kernel as `p[s][a][s']`.
    #[pyo3(signature = (dense_kernel=false))]
    fn to_json(&self, dense_kernel: bool) -> PyResult<String> {
        let s = rrl::io::result::Solution::from_report(&self.report, &self.spec, dense_kernel)
            .map_err(input_error)?;
        serde_json::to_string(&s).map_err(|e| SolverError::new_err(e.to_string()))
    }
}

fn status_name(s: Status) -> String {
    serde_json::to_value(s)
        .ok()
        .and_then(|v| v.as_str().map(str::to_string))
        .unwrap_or_default()
}

/// A report as a dict of plain values and numpy arrays.
fn report_dict<'py>(
    py: Python<'py>,
    r: &Report,
    b: &Built,
    history: Option<&History>,
) -> PyResult<Bound<'py, PyDict>> {
    let (ns, na) = (b.mdp.n_states(), b.mdp.n_actions());
    let d = PyDict::new(py);
    d.set_item("status", status_name(r.status))?;
    d.set_item("message", &r.message)?;
    d.set_item("algorithm", &r.algorithm)?;
    d.set_item("objective", r.objective)?;
    d.set_item(
        "objective_sense",
        serde_json::to_value(r.objective_sense)
            .ok()
            .and_then(|v| v.as_str().map(str::to_string)),
    )?;
    d.set_item("worst_case", r.worst_case)?;
    d.set_item("lower_bound", r.certificate.map(|c| c.lower_bound))?;
    d.set_item("gap", r.certificate.map(|c| c.gap))?;
    d.set_item(
        "policy",
        r.policy.clone().into_pyarray(py).reshape(vec![ns, na])?,
    )?;
    d.set_item(
        "occupancy",
        r.occupancy.clone().into_pyarray(py).reshape(vec![ns, na])?,
    )?;
    d.set_item("values", r.values.clone().map(|v| v.into_pyarray(py)))?;
    // The kernel sparse (entries of the pattern) and, for the Python side, its dense form.
    let pat = r.kernel.pattern();
    let rows: Vec<u64> = pat.row_ptr().iter().map(|&x| x as u64).collect();
    let cols: Vec<u64> = pat.cols().iter().map(|&x| u64::from(x)).collect();
    d.set_item("kernel_row_ptr", rows.into_pyarray(py))?;
    d.set_item("kernel_cols", cols.into_pyarray(py))?;
    d.set_item("kernel_values", r.kernel.values().to_vec().into_pyarray(py))?;
    d.set_item("shape", (ns, na))?;
    d.set_item("iterations", r.iterations)?;
    d.set_item("samples", r.samples)?;
    d.set_item("seconds", r.seconds)?;
    d.set_item("seed", r.seed)?;
    d.set_item(
        "handle",
        Py::new(
            py,
            ReportHandle {
                report: r.clone(),
                spec: b.spec.clone(),
            },
        )?,
    )?;
    if let Some(h) = history {
        let col = |f: &dyn Fn(&IterRecord) -> f64| -> Vec<f64> { h.0.iter().map(f).collect() };
        let hd = PyDict::new(py);
        hd.set_item("phase", col(&|r| f64::from(r.phase)).into_pyarray(py))?;
        hd.set_item("iteration", col(&|r| r.iteration as f64).into_pyarray(py))?;
        hd.set_item("objective", col(&|r| r.objective).into_pyarray(py))?;
        hd.set_item(
            "grad_map_theta",
            col(&|r| r.grad_map_theta).into_pyarray(py),
        )?;
        hd.set_item("grad_map_xi", col(&|r| r.grad_map_xi).into_pyarray(py))?;
        hd.set_item(
            "residual",
            col(&|r| r.residual.unwrap_or(f64::NAN)).into_pyarray(py),
        )?;
        hd.set_item("samples", col(&|r| r.samples as f64).into_pyarray(py))?;
        hd.set_item("seconds", col(&|r| r.seconds).into_pyarray(py))?;
        d.set_item("history", hd)?;
    }
    Ok(d)
}

/// A policy (S, A) from numpy, checked against the model.
fn policy_of(b: &Built, policy: &Bound<'_, PyAny>) -> PyResult<Vec<f64>> {
    let (shape, data) = array(policy, "policy")?;
    let (ns, na) = (b.mdp.n_states(), b.mdp.n_actions());
    if shape != [ns, na] {
        return Err(input_error(format!(
            "policy: shape {shape:?}, expected ({ns}, {na})"
        )));
    }
    let rows: Vec<Vec<f64>> = data.chunks(na).map(<[f64]>::to_vec).collect();
    let json = serde_json::json!({ "policy": rows }).to_string();
    rrl::problem::read_policy(&json, &b.mdp, "policy").map_err(input_error)
}

#[pymethods]
impl Problem {
    /// From the JSON of a problem's tables; `model` replaces `[mdp]`; `utility` (an object
    /// with `value` and `gradient`) replaces the utility.
    #[new]
    #[pyo3(signature = (spec_json, model=None, utility=None, convex=true))]
    fn new(
        spec_json: &str,
        model: Option<&Model>,
        utility: Option<Py<PyAny>>,
        convex: bool,
    ) -> PyResult<Self> {
        let json = if model.is_some() {
            // The model is given: a placeholder source keeps the specification complete.
            let mut v: serde_json::Value = serde_json::from_str(spec_json)
                .map_err(|e| input_error(format!("problem: {e}")))?;
            if let Some(o) = v.as_object_mut() {
                o.entry("mdp")
                    .or_insert_with(|| serde_json::json!({"source": "paper-appendix-a"}));
            }
            v.to_string()
        } else {
            spec_json.to_string()
        };
        Ok(Problem {
            spec: spec_from_json(&json, None)?,
            model: model.map(|m| m.mdp.clone()),
            utility: utility.map(|u| (u, convex)),
        })
    }

    /// A problem from problem-file text; `origin` names it in errors, `base` is the folder
    /// relative paths are read from.
    #[staticmethod]
    #[pyo3(signature = (text, origin="problem", base=None))]
    fn from_toml(text: &str, origin: &str, base: Option<std::path::PathBuf>) -> PyResult<Self> {
        let mut spec = rrl::io::problem::from_toml(text, origin).map_err(input_error)?;
        spec.file = base.map(|b| b.join(origin));
        Ok(Problem {
            spec,
            model: None,
            utility: None,
        })
    }

    /// A problem file.
    #[staticmethod]
    fn load(path: std::path::PathBuf) -> PyResult<Self> {
        Ok(Problem {
            spec: rrl::io::problem::load(&path).map_err(input_error)?,
            model: None,
            utility: None,
        })
    }

    /// The specification as problem-file TOML.
    fn to_toml(&self) -> String {
        rrl::io::problem::to_toml(&self.spec)
    }

    /// Solves; returns the report as a dict (with `history` when `keep_history`).
    #[pyo3(signature = (seed=None, certify=false, callback=None, every=1, keep_history=true))]
    fn solve<'py>(
        &self,
        py: Python<'py>,
        seed: Option<u64>,
        certify: bool,
        callback: Option<Py<PyAny>>,
        every: usize,
        keep_history: bool,
    ) -> PyResult<Bound<'py, PyDict>> {
        let mut built = self.built(py)?;
        if let Some(s) = seed {
            built.spec.solver.seed = Some(s);
        }
        let cancel = Arc::new(AtomicBool::new(false));
        let limits = Limits {
            cancel: Some(cancel.clone()),
            log_every: callback.as_ref().map(|_| every),
            ..Limits::default()
        };
        let mut history = History::default();
        let mut cb = callback.map(|f| Callback { f, error: None });
        let out = {
            let b = &built;
            let history = &mut history;
            let cb = &mut cb;
            interruptible(py, &cancel, move || {
                let mut observers: Vec<&mut dyn Observer> = Vec::new();
                if keep_history {
                    observers.push(history);
                }
                if let Some(c) = cb.as_mut() {
                    observers.push(c);
                }
                let mut r = rrl::problem::solve(b, &mut observers, limits)?;
                if certify {
                    rrl::problem::certify(b, &mut r)?;
                }
                Ok::<Report, RunError>(r)
            })?
        };
        if let Some(Callback { error: Some(e), .. }) = cb {
            return Err(e);
        }
        let report = out.map_err(run_error)?;
        if report.status == Status::Interrupted {
            return Err(PyKeyboardInterrupt::new_err("interrupted"));
        }
        report_dict(py, &report, &built, keep_history.then_some(&history))
    }

    /// The worst case of a policy (S, A); with `certify`, a lower bound and the gap too.
    #[pyo3(signature = (policy, certify=false))]
    fn evaluate<'py>(
        &self,
        py: Python<'py>,
        policy: &Bound<'py, PyAny>,
        certify: bool,
    ) -> PyResult<Bound<'py, PyDict>> {
        let built = self.built(py)?;
        let pi = policy_of(&built, policy)?;
        let cancel = Arc::new(AtomicBool::new(false));
        let b = &built;
        let report = interruptible(py, &cancel, move || {
            if certify {
                rrl::problem::certify_policy(b, pi)
            } else {
                rrl::problem::evaluate(b, &pi)
            }
        })?
        .map_err(run_error)?;
        report_dict(py, &report, &built, None)
    }

    /// Seconds per build and solve in Rust alone, the mean of `reps` (no Python objects made):
    /// the baseline of the Python call-overhead benchmark (`benches/overhead.py`).
    fn native_seconds(&self, py: Python<'_>, reps: usize) -> PyResult<f64> {
        let clock = std::time::Instant::now();
        for _ in 0..reps.max(1) {
            let b = self.built(py)?;
            rrl::problem::solve(&b, &mut [], Limits::default()).map_err(run_error)?;
        }
        Ok(clock.elapsed().as_secs_f64() / reps.max(1) as f64)
    }

    /// The model the problem runs on.
    fn model(&self, py: Python<'_>) -> PyResult<Model> {
        Ok(Model {
            mdp: self.built(py)?.mdp,
        })
    }
}

/// The paper's Appendix-A experiment: returns the summary and the history.
#[pyfunction]
#[pyo3(signature = (quick=false, exact=false, seed=0, batch=None, estimator="score", budget=None, ema=None))]
#[allow(clippy::too_many_arguments)]
fn reproduce<'py>(
    py: Python<'py>,
    quick: bool,
    exact: bool,
    seed: u64,
    batch: Option<usize>,
    estimator: &str,
    budget: Option<f64>,
    ema: Option<f64>,
) -> PyResult<Bound<'py, PyDict>> {
    let mut preset = rrl::preset::PaperAppendixA::new();
    if quick {
        preset = preset.quick();
    }
    if exact {
        preset = preset.exact();
    }
    if let Some(m) = batch {
        if m == 0 {
            return Err(input_error("batch must be at least 1"));
        }
        preset = preset.with_batch(m);
    }
    if let Some(x) = budget {
        if !(x.is_finite() && x > 0.0) {
            return Err(input_error(format!(
                "budget must be positive and finite, got {x}"
            )));
        }
        preset = preset.with_budget(x);
    }
    preset.settings.estimator = match estimator {
        "score" => rrl::solve::algorithm1::Estimator::Score,
        "baseline" => rrl::solve::algorithm1::Estimator::Baseline,
        "model-based" => rrl::solve::algorithm1::Estimator::ModelBased,
        other => {
            return Err(input_error(format!(
                "estimator {other:?}: expected \"score\", \"baseline\" or \"model-based\""
            )))
        }
    };
    if let Some(eta) = ema {
        if !(0.0..=1.0).contains(&eta) {
            return Err(input_error(format!(
                "ema must be in [0, 1] (0: none), got {eta}"
            )));
        }
        preset.settings.ema = eta;
    }
    preset.settings.seed = seed;
    let cancel = Arc::new(AtomicBool::new(false));
    let mut history = History::default();
    let (p, h) = (&preset, &mut history);
    let limits = Limits {
        cancel: Some(cancel.clone()),
        ..Limits::default()
    };
    let result = interruptible(py, &cancel, move || {
        let alg = rrl::solve::Algorithm1::new(
            &p.problem,
            &p.set,
            p.settings.clone(),
            p.theta0.clone(),
            p.xi0.clone(),
        )?;
        rrl::solve::run(alg, &mut [h], limits)
    })?
    .map_err(|e| SolverError::new_err(e.to_string()))?;
    if result.status == Status::Interrupted {
        return Err(PyKeyboardInterrupt::new_err("interrupted"));
    }
    let summary = preset.summary(&result, &history.0[0], quick);
    let json = serde_json::to_string(&summary).map_err(|e| SolverError::new_err(e.to_string()))?;
    let d = PyDict::new(py);
    d.set_item("summary_json", json)?;
    let log: Vec<String> = history
        .0
        .iter()
        .map(|r| serde_json::to_string(r).unwrap_or_default())
        .collect();
    d.set_item("log", log)?;
    Ok(d)
}

/// The rrl version.
#[pyfunction]
fn version() -> &'static str {
    rrl::VERSION
}

/// The native module.
#[pymodule]
fn _rrl(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Model>()?;
    m.add_class::<Problem>()?;
    m.add_class::<ReportHandle>()?;
    m.add_function(wrap_pyfunction!(reproduce, m)?)?;
    m.add_function(wrap_pyfunction!(version, m)?)?;
    m.add_function(wrap_pyfunction!(plot::plot_lines, m)?)?;
    m.add("InputError", m.py().get_type::<InputError>())?;
    m.add("SolverError", m.py().get_type::<SolverError>())?;
    Ok(())
}
