//! Robust Bellman operators and robust evaluation of a fixed policy (SPEC §9).
//!
//! Everything is in the internal cost sense: nature maximizes the cost (`Nature::Adversarial`)
//! or, for the optimistic variants CRAAM offers, minimizes it (`Nature::Optimistic`). Values
//! are mapped back to the model's sense by the callers that report them.

pub mod evaluate;

pub use evaluate::{robust_evaluate, RobustEvalSettings, RobustEvaluation};

use crate::ambiguity::{Objective, OracleScratch, RectangularSet};
use crate::eval::linear::{LinearSettings, LinearWorkspace, PolicyMatrix};
use crate::eval::EvalError;
use crate::model::{Kernel, Mdp};

/// Whether nature works against the agent or for it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Nature {
    /// Nature picks the worst kernel (robust).
    #[default]
    Adversarial,
    /// Nature picks the best kernel (optimistic).
    Optimistic,
}

/// A robust MDP: costs and discount of an [`Mdp`] with an ambiguity set around its kernel.
pub struct RobustMdp<'a> {
    pub mdp: &'a Mdp,
    pub set: &'a dyn RectangularSet,
    pub nature: Nature,
    /// Whether some row of the set's pattern lists every state.
    dense_rows: bool,
}

/// Buffers for the operators.
#[derive(Default)]
pub struct BellmanWorkspace {
    order: Vec<u32>,
    neg: Vec<f64>,
    local: Local,
}

/// Per-thread buffers of the oracles.
#[derive(Default)]
struct Local {
    scratch: OracleScratch,
    unit: Vec<f64>,
    /// A full-length kernel buffer (parallel sweeps write their states' rows here first).
    xi: Vec<f64>,
    pi: Vec<f64>,
}

thread_local! {
    static LOCAL: std::cell::RefCell<Local> = std::cell::RefCell::new(Local::default());
}

/// States per task in a parallel sweep, and the fewest states worth splitting.
const STATE_CHUNK: usize = 16;
const PARALLEL_MIN_STATES: usize = 64;

impl BellmanWorkspace {
    /// Sorts the states by ascending `v` (by descending `v` for an optimistic nature, which
    /// maximizes `−v`); only where some row is dense, the rows that read it.
    fn sort(&mut self, v: &[f64], nature: Nature, dense_rows: bool) {
        self.order.clear();
        self.neg.clear();
        self.neg.extend(v.iter().map(|x| -x));
        if !dense_rows {
            return;
        }
        self.order.extend(0..v.len() as u32);
        match nature {
            Nature::Adversarial => self
                .order
                .sort_unstable_by(|&i, &j| v[i as usize].total_cmp(&v[j as usize])),
            Nature::Optimistic => {
                self.order
                    .sort_unstable_by(|&i, &j| v[j as usize].total_cmp(&v[i as usize]));
            }
        }
    }

    /// Keeps the order exact after `v[s]` changed (Gauss-Seidel): move `s` to its new place.
    fn reorder(&mut self, s: usize, v: &[f64], nature: Nature) {
        if self.order.is_empty() {
            return;
        }
        let key = |i: u32| match nature {
            Nature::Adversarial => v[i as usize],
            Nature::Optimistic => -v[i as usize],
        };
        let from = self
            .order
            .iter()
            .position(|&i| i as usize == s)
            .expect("state in order");
        self.order.remove(from);
        let k = key(s as u32);
        let to = self.order.partition_point(|&i| key(i) < k);
        self.order.insert(to, s as u32);
    }
}

impl<'a> RobustMdp<'a> {
    pub fn new(mdp: &'a Mdp, set: &'a dyn RectangularSet, nature: Nature) -> Self {
        let p = set.pattern();
        let ns = p.n_states();
        let dense_rows = (0..ns * p.n_actions()).any(|r| p.row_ptr()[r + 1] - p.row_ptr()[r] == ns);
        RobustMdp {
            mdp,
            set,
            nature,
            dense_rows,
        }
    }
    pub fn n_states(&self) -> usize {
        self.mdp.n_states()
    }
    pub fn n_actions(&self) -> usize {
        self.mdp.n_actions()
    }
    pub fn gamma(&self) -> f64 {
        self.mdp.gamma()
    }
    /// A kernel buffer on the set's pattern, holding the nominal kernel.
    pub fn nominal(&self) -> Kernel {
        self.set.nominal().clone()
    }

    /// One state of the fixed-policy operator: `Σ_a π_a c_a + γ · (max or min over the state's
    /// kernels of Σ_a π_a ⟨ξ_a, v⟩)`. Writes the state's rows of `xi`.
    #[allow(clippy::too_many_arguments)]
    fn policy_state(
        &self,
        s: usize,
        pi_s: &[f64],
        v: &[f64],
        order: &[u32],
        neg: &[f64],
        xi: &mut [f64],
        lo: &mut Local,
    ) -> f64 {
        let na = self.n_actions();
        let c = &self.mdp.cost()[s * na..(s + 1) * na];
        let base: f64 = (0..na).map(|a| pi_s[a] * c[a]).sum();
        let g = self.gamma();
        match self.nature {
            Nature::Adversarial => {
                let obj = Objective {
                    v,
                    order: (!order.is_empty()).then_some(order),
                };
                base + g * self.set.worst_case(s, pi_s, obj, xi, &mut lo.scratch)
            }
            Nature::Optimistic => {
                let obj = Objective {
                    v: neg,
                    order: (!order.is_empty()).then_some(order),
                };
                base - g * self.set.worst_case(s, pi_s, obj, xi, &mut lo.scratch)
            }
        }
    }

    /// One state of the optimal operator; writes `π(·|s)` and the state's rows of `xi`.
    #[allow(clippy::too_many_arguments)]
    fn optimal_state(
        &self,
        s: usize,
        v: &[f64],
        order: &[u32],
        neg: &[f64],
        pi_s: &mut [f64],
        xi: &mut [f64],
        lo: &mut Local,
    ) -> f64 {
        let na = self.n_actions();
        let c = &self.mdp.cost()[s * na..(s + 1) * na];
        let g = self.gamma();
        match self.nature {
            Nature::Adversarial => {
                let obj = Objective {
                    v,
                    order: (!order.is_empty()).then_some(order),
                };
                self.set
                    .robust_choice(s, c, g, obj, pi_s, xi, &mut lo.scratch)
            }
            Nature::Optimistic => {
                // min_π min_ξ: deterministic; each action with the whole budget on its row.
                let obj = Objective {
                    v: neg,
                    order: (!order.is_empty()).then_some(order),
                };
                let (mut best, mut arg) = (f64::INFINITY, 0);
                for a in 0..na {
                    let q = c[a] - g * self.set.row_worst(s, a, obj, xi, &mut lo.scratch);
                    if q < best {
                        (best, arg) = (q, a);
                    }
                }
                pi_s.fill(0.0);
                pi_s[arg] = 1.0;
                lo.unit.clear();
                lo.unit.extend((0..na).map(|a| f64::from(a == arg)));
                let unit = std::mem::take(&mut lo.unit);
                self.set.worst_case(s, &unit, obj, xi, &mut lo.scratch);
                lo.unit = unit;
                best
            }
        }
    }

    /// `out = T_π v` (robust policy evaluation operator), with nature's response in `xi`.
    pub fn bellman_policy(
        &self,
        pi: &[f64],
        v: &[f64],
        out: &mut [f64],
        xi: &mut [f64],
        ws: &mut BellmanWorkspace,
    ) {
        let na = self.n_actions();
        ws.sort(v, self.nature, self.dense_rows);
        let (order, neg) = (&ws.order[..], &ws.neg[..]);
        self.sweep(out, None, xi, &mut ws.local, |s, _pi_s, xi, lo| {
            self.policy_state(s, &pi[s * na..(s + 1) * na], v, order, neg, xi, lo)
        });
    }

    /// Runs `body(s, π(·|s) buffer, kernel buffer, locals)` for every state into `out` (and `pi`),
    /// in parallel over fixed chunks of states when the model is large: each task writes its
    /// states' rows into a thread-local kernel buffer and copies them into its own piece of
    /// `xi`. Every state is computed alone, so the results do not depend on the thread count.
    fn sweep(
        &self,
        out: &mut [f64],
        pi: Option<&mut [f64]>,
        xi: &mut [f64],
        local: &mut Local,
        body: impl Fn(usize, &mut [f64], &mut [f64], &mut Local) -> f64 + Sync,
    ) {
        use rayon::prelude::*;
        let (ns, na) = (self.n_states(), self.n_actions());
        let p = self.set.pattern();
        let mut no_pi = Vec::new();
        let pi = match pi {
            Some(pi) => pi,
            None => {
                no_pi.resize(ns * na, 0.0);
                &mut no_pi[..]
            }
        };
        if ns < PARALLEL_MIN_STATES || rayon::current_num_threads() == 1 {
            for s in 0..ns {
                out[s] = body(s, &mut pi[s * na..(s + 1) * na], xi, local);
            }
            return;
        }
        // Pieces of whole state chunks: (first state, values, policy rows, kernel entries).
        let mut pieces = Vec::with_capacity(ns.div_ceil(STATE_CHUNK));
        let (mut o, mut q, mut x) = (out, pi, xi);
        let mut s0 = 0;
        while s0 < ns {
            let s1 = (s0 + STATE_CHUNK).min(ns);
            let entries = p.state_rows(s1 - 1).end - p.state_rows(s0).start;
            let (oh, ot) = std::mem::take(&mut o).split_at_mut(s1 - s0);
            let (qh, qt) = std::mem::take(&mut q).split_at_mut((s1 - s0) * na);
            let (xh, xt) = std::mem::take(&mut x).split_at_mut(entries);
            pieces.push((s0, oh, qh, xh));
            (o, q, x) = (ot, qt, xt);
            s0 = s1;
        }
        let nnz = p.nnz();
        pieces.into_par_iter().for_each(|(s0, oc, qc, xc)| {
            LOCAL.with(|cell| {
                let mut lo = cell.borrow_mut();
                let lo = &mut *lo;
                lo.xi.resize(nnz, 0.0);
                lo.pi.resize(na, 0.0);
                let mut buf = std::mem::take(&mut lo.xi);
                let mut pib = std::mem::take(&mut lo.pi);
                for (i, v) in oc.iter_mut().enumerate() {
                    *v = body(s0 + i, &mut pib, &mut buf, lo);
                    qc[i * na..(i + 1) * na].copy_from_slice(&pib);
                }
                let start = p.state_rows(s0).start;
                xc.copy_from_slice(&buf[start..start + xc.len()]);
                lo.xi = buf;
                lo.pi = pib;
            })
        });
    }

    /// `out = T v` (robust optimal operator), with the agent's robust choice in `pi` and
    /// nature's response in `xi`.
    pub fn bellman_optimal(
        &self,
        v: &[f64],
        out: &mut [f64],
        pi: &mut [f64],
        xi: &mut [f64],
        ws: &mut BellmanWorkspace,
    ) {
        ws.sort(v, self.nature, self.dense_rows);
        let (order, neg) = (&ws.order[..], &ws.neg[..]);
        self.sweep(out, Some(pi), xi, &mut ws.local, |s, pi_s, xi, lo| {
            self.optimal_state(s, v, order, neg, pi_s, xi, lo)
        });
    }

    /// One Gauss-Seidel sweep of `T` in place; returns `max_s |v_new(s) − v_old(s)|`.
    pub fn gauss_seidel_optimal(
        &self,
        v: &mut [f64],
        pi: &mut [f64],
        xi: &mut [f64],
        ws: &mut BellmanWorkspace,
    ) -> f64 {
        let na = self.n_actions();
        ws.sort(v, self.nature, self.dense_rows);
        let mut change = 0.0f64;
        for s in 0..self.n_states() {
            let new = self.optimal_state(
                s,
                v,
                &ws.order,
                &ws.neg,
                &mut pi[s * na..(s + 1) * na],
                xi,
                &mut ws.local,
            );
            change = change.max((new - v[s]).abs());
            v[s] = new;
            ws.neg[s] = -new;
            ws.reorder(s, v, self.nature);
        }
        change
    }

    /// `v = (I − γ P_{π,ξ})⁻¹ c_π`: the value of `π` under the fixed kernel `ξ` (set pattern).
    pub fn evaluate_fixed(
        &self,
        pi: &[f64],
        xi: &[f64],
        v: &mut [f64],
        lin: &mut LinearEval,
    ) -> Result<(), EvalError> {
        let p = self.set.pattern();
        let (ns, na) = (self.n_states(), self.n_actions());
        lin.rhs.resize(ns, 0.0);
        let c = self.mdp.cost();
        for s in 0..ns {
            lin.rhs[s] = (0..na).map(|a| pi[s * na + a] * c[s * na + a]).sum();
        }
        if LinearWorkspace::needs_weights(&lin.settings, p) {
            PolicyMatrix::fill_weights(p, xi, pi, &mut lin.weights, &mut lin.weights_t);
        }
        let m = PolicyMatrix {
            pattern: p,
            kernel: xi,
            pi,
            gamma: self.gamma(),
            weights: &lin.weights,
            weights_t: &lin.weights_t,
        };
        lin.workspace.prepare(&m, &lin.settings)?;
        lin.workspace.solve(&m, &lin.settings, false, &lin.rhs, v)?;
        Ok(())
    }

    /// [`Self::evaluate_policy`] from `v = 0` and the nominal kernel: the robust values of `π`,
    /// nature's worst kernel for it (set pattern) and the last residual.
    pub fn policy_values(
        &self,
        pi: &[f64],
        residual: f64,
        max_solves: usize,
        ws: &mut BellmanWorkspace,
        lin: &mut LinearEval,
    ) -> Result<(Vec<f64>, Vec<f64>, f64), EvalError> {
        let mut v = vec![0.0; self.n_states()];
        let mut xi = self.set.nominal().values().to_vec();
        let (_, r) = self.evaluate_policy(pi, &mut v, &mut xi, residual, max_solves, ws, lin)?;
        Ok((v, xi, r))
    }

    /// Robust evaluation of a fixed policy: the fixed point of `T_π`, by policy iteration for
    /// nature (respond to `v`, solve the linear system under that kernel, repeat), starting
    /// from `v`. Stops when `‖T_π v − v‖∞ ≤ residual`; returns the number of linear solves and
    /// the last residual, with `v = T_π v` and nature's response in `xi`.
    #[allow(clippy::too_many_arguments)]
    pub fn evaluate_policy(
        &self,
        pi: &[f64],
        v: &mut [f64],
        xi: &mut [f64],
        residual: f64,
        max_solves: usize,
        ws: &mut BellmanWorkspace,
        lin: &mut LinearEval,
    ) -> Result<(usize, f64), EvalError> {
        let ns = self.n_states();
        let mut tv = vec![0.0; ns];
        let mut solves = 0;
        loop {
            self.bellman_policy(pi, v, &mut tv, xi, ws);
            let r = sup_dist(&tv, v);
            v.copy_from_slice(&tv);
            if r <= residual || solves >= max_solves {
                return Ok((solves, r));
            }
            self.evaluate_fixed(pi, xi, v, lin)?;
            solves += 1;
        }
    }
}

/// Linear-solve state for [`RobustMdp::evaluate_fixed`].
#[derive(Default)]
pub struct LinearEval {
    pub settings: LinearSettings,
    workspace: LinearWorkspace,
    weights: Vec<f64>,
    weights_t: Vec<f64>,
    rhs: Vec<f64>,
}

impl LinearEval {
    pub fn new(settings: LinearSettings) -> Self {
        LinearEval {
            settings,
            ..LinearEval::default()
        }
    }
}

/// `max_i |a_i − b_i|`.
pub fn sup_dist(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}
