//! Robust Bellman operators and robust evaluation of a fixed policy (SPEC §9).
//!
//! Everything is in the internal cost sense: nature maximizes the cost (`Nature::Adversarial`)
//! or, for the optimistic variants CRAAM offers, minimizes it (`Nature::Optimistic`). Values
//! are mapped back to the model's sense by the callers that report them.

pub mod evaluate;

pub use evaluate::{respond_with, robust_evaluate, Response, RobustEvalSettings, RobustEvaluation};

use crate::ambiguity::{KernelRows, Objective, OracleScratch, RectangularSet};
use crate::eval::linear::{for_row_chunks, LinearSettings, LinearWorkspace, PolicyMatrix};
use crate::eval::EvalError;
use crate::model::{Kernel, Mdp, TransitionCost};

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
///
/// The cost of a transition is `c(s,a) + c(s,a,s')`: a part per pair and, where the costs sit
/// on the transitions, a part per entry of the set's pattern (SPEC §1: nature moves the cost
/// with the mass, `z_{s'} = c(s,a,s') + γ v(s')`). Rows whose entries all cost the same fold
/// into the per-pair part, so only states with rows of unequal costs pay for the entry form.
pub struct RobustMdp<'a> {
    /// The nominal model.
    pub mdp: &'a Mdp,
    /// The ambiguity set.
    pub set: &'a dyn RectangularSet,
    /// Adversarial (robust) or cooperative (optimistic) nature.
    pub nature: Nature,
    /// Whether some row of the set's pattern lists every state.
    dense_rows: bool,
    /// Cost per pair `c(s, a)` (internal sense).
    cost: Vec<f64>,
    /// Per-entry costs of the states with rows of unequal costs, on the set's pattern.
    entry: Option<EntryCosts>,
}

/// The per-entry part of the costs (see [`RobustMdp`]).
struct EntryCosts {
    cost: Vec<f64>,
    /// Whether state `s` has a row with unequal entry costs.
    states: Vec<bool>,
    /// `k − (first entry of k's state)`: reads a state's objective from its own buffer.
    local: Vec<u32>,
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
    /// The per-entry objective of one state.
    z: Vec<f64>,
    /// Per-pair costs of one state with unavailable actions priced out.
    c: Vec<f64>,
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
    /// The robust MDP of the model's own costs (on its transitions where it has them).
    pub fn new(mdp: &'a Mdp, set: &'a dyn RectangularSet, nature: Nature) -> Self {
        match mdp.transition_cost() {
            Some(tc) => {
                let zero = vec![0.0; mdp.cost().len()];
                RobustMdp::with_costs(mdp, set, nature, zero, Some(tc))
            }
            None => RobustMdp::with_costs(mdp, set, nature, mdp.cost().to_vec(), None),
        }
    }

    /// The robust MDP with cost `cost(s, a) + transition(s, a, s')` (internal sense) on the
    /// model's discount, initial distribution and action sets.
    pub fn with_costs(
        mdp: &'a Mdp,
        set: &'a dyn RectangularSet,
        nature: Nature,
        mut cost: Vec<f64>,
        transition: Option<&TransitionCost>,
    ) -> Self {
        let p = set.pattern();
        let ns = p.n_states();
        let na = p.n_actions();
        let ptr = p.row_ptr();
        let dense_rows = (0..ns * na).any(|r| ptr[r + 1] - ptr[r] == ns);
        let entry = transition.and_then(|tc| {
            // The costs on the set's pattern: borrowed when it is the model's own.
            let ec: std::borrow::Cow<'_, [f64]> = if tc.is_on(p) {
                std::borrow::Cow::Borrowed(tc.values())
            } else {
                std::borrow::Cow::Owned(tc.on_pattern(p))
            };
            let row = |r: usize| &ec[ptr[r]..ptr[r + 1]];
            let uneven = |r: usize| row(r).iter().any(|&c| c != row(r)[0]);
            let states: Vec<bool> = (0..ns)
                .map(|s| (0..na).any(|a| uneven(s * na + a)))
                .collect();
            // Rows of states without uneven rows fold into the per-pair costs.
            for r in 0..ns * na {
                if !states[r / na] {
                    cost[r] += row(r).first().copied().unwrap_or(0.0);
                }
            }
            if !states.iter().any(|&b| b) {
                return None;
            }
            let mut local = vec![0u32; p.nnz()];
            for s in 0..ns {
                let rows = p.state_rows(s);
                for k in rows.clone() {
                    local[k] = (k - rows.start) as u32;
                }
            }
            Some(EntryCosts {
                cost: ec.into_owned(),
                states,
                local,
            })
        });
        RobustMdp {
            mdp,
            set,
            nature,
            dense_rows,
            cost,
            entry,
        }
    }

    /// The per-entry objective of state `s` into `lo.z`: `±(c(s,a,s') + γ v(s'))`, when the
    /// state has rows with unequal entry costs.
    fn entry_objective(&self, s: usize, v: &[f64], lo: &mut Local) -> bool {
        let Some(e) = &self.entry else { return false };
        if !e.states[s] {
            return false;
        }
        let p = self.set.pattern();
        let rows = p.state_rows(s);
        let (g, cols) = (self.gamma(), p.cols());
        let sign = match self.nature {
            Nature::Adversarial => 1.0,
            Nature::Optimistic => -1.0,
        };
        lo.z.clear();
        lo.z.extend(rows.map(|k| sign * (e.cost[k] + g * v[cols[k] as usize])));
        true
    }

    /// The state's per-pair costs, with actions the state does not offer priced above
    /// anything an offered action can cost (so no robust choice takes them), into `lo.c`;
    /// `scale` bounds `|γ ⟨ξ, v⟩|` (or the per-entry objective) over the state's rows.
    fn priced_costs(&self, s: usize, scale: f64, lo: &mut Local) {
        let na = self.n_actions();
        let c = &self.cost[s * na..(s + 1) * na];
        lo.c.clear();
        lo.c.extend_from_slice(c);
        let top = c.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        let price = 2.0 * (top + scale) + 1.0;
        for a in 0..na {
            if !self.mdp.is_available(s, a) {
                lo.c[a] = price;
            }
        }
    }
    /// Number of states.
    pub fn n_states(&self) -> usize {
        self.mdp.n_states()
    }
    /// Number of actions.
    pub fn n_actions(&self) -> usize {
        self.mdp.n_actions()
    }
    /// Discount factor γ.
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
        xi: &mut KernelRows<'_>,
        lo: &mut Local,
    ) -> f64 {
        let na = self.n_actions();
        let c = &self.cost[s * na..(s + 1) * na];
        let base: f64 = (0..na).map(|a| pi_s[a] * c[a]).sum();
        let g = self.gamma();
        if self.entry_objective(s, v, lo) {
            let e = self.entry.as_ref().expect("entry costs");
            let obj = Objective::per_entry(&lo.z, &e.local);
            let w = self.set.worst_case(s, pi_s, obj, xi, &mut lo.scratch);
            return match self.nature {
                Nature::Adversarial => base + w,
                Nature::Optimistic => base - w,
            };
        }
        match self.nature {
            Nature::Adversarial => {
                let obj = Objective {
                    v,
                    order: (!order.is_empty()).then_some(order),
                    cols: None,
                };
                base + g * self.set.worst_case(s, pi_s, obj, xi, &mut lo.scratch)
            }
            Nature::Optimistic => {
                let obj = Objective {
                    v: neg,
                    order: (!order.is_empty()).then_some(order),
                    cols: None,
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
        xi: &mut KernelRows<'_>,
        lo: &mut Local,
    ) -> f64 {
        let na = self.n_actions();
        let per_entry = self.entry_objective(s, v, lo);
        let z = std::mem::take(&mut lo.z);
        // With an objective per entry, γ is inside it.
        let (obj_v, g) = if per_entry {
            (&z[..], 1.0)
        } else {
            (v, self.gamma())
        };
        // Actions the state does not offer are priced out (only where some state lacks one).
        let masked = !self.mdp.available().is_empty();
        let priced = masked.then(|| {
            let scale = if per_entry {
                z.iter().fold(0.0f64, |m, x| m.max(x.abs()))
            } else {
                let p = self.set.pattern();
                let cols = &p.cols()[p.state_rows(s)];
                g * cols.iter().fold(0.0f64, |m, &j| m.max(v[j as usize].abs()))
            };
            self.priced_costs(s, scale, lo);
            std::mem::take(&mut lo.c)
        });
        let c: &[f64] = match &priced {
            Some(c) => c,
            None => &self.cost[s * na..(s + 1) * na],
        };
        let entry = match (per_entry, &self.entry) {
            (true, Some(e)) => Some((&z[..], &e.local[..])),
            _ => None,
        };
        let objective = |v| objective(v, order, entry);
        let value = match self.nature {
            Nature::Adversarial => {
                let obj = objective(obj_v);
                self.set
                    .robust_choice(s, c, g, obj, pi_s, xi, &mut lo.scratch)
            }
            Nature::Optimistic => {
                // min_π min_ξ: deterministic; each action with the whole budget on its row.
                let obj = objective(neg);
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
        };
        lo.z = z;
        if let Some(c) = priced {
            lo.c = c;
        }
        value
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

    /// Runs `body(s, π(·|s) buffer, kernel rows, locals)` for every state into `out` (and
    /// `pi`), in parallel over fixed chunks of states when the model is large: each task writes
    /// its states' rows straight into its own window of `xi`. Every state is computed alone,
    /// so the results do not depend on the thread count. An empty `xi` for a nominal-only set
    /// (see [`Self::kernel_buffer`]) gives each state a scratch window of its own rows instead.
    fn sweep(
        &self,
        out: &mut [f64],
        pi: Option<&mut [f64]>,
        xi: &mut [f64],
        local: &mut Local,
        body: impl Fn(usize, &mut [f64], &mut KernelRows<'_>, &mut Local) -> f64 + Sync,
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
        let scratch_rows = self.no_buffer(xi);
        if ns < PARALLEL_MIN_STATES || rayon::current_num_threads() == 1 {
            if scratch_rows {
                let mut scratch = Vec::new();
                for s in 0..ns {
                    let mut rows = self.state_scratch(s, &mut scratch);
                    out[s] = body(s, &mut pi[s * na..(s + 1) * na], &mut rows, local);
                }
                return;
            }
            let mut rows = KernelRows::whole(xi);
            for s in 0..ns {
                out[s] = body(s, &mut pi[s * na..(s + 1) * na], &mut rows, local);
            }
            return;
        }
        if scratch_rows {
            let pieces: Vec<_> = out
                .chunks_mut(STATE_CHUNK)
                .zip(pi.chunks_mut(STATE_CHUNK * na))
                .enumerate()
                .collect();
            pieces.into_par_iter().for_each(|(c, (oc, qc))| {
                LOCAL.with(|cell| {
                    let mut lo = cell.borrow_mut();
                    let lo = &mut *lo;
                    let mut scratch = Vec::new();
                    for (i, v) in oc.iter_mut().enumerate() {
                        let s = c * STATE_CHUNK + i;
                        let mut rows = self.state_scratch(s, &mut scratch);
                        *v = body(s, &mut qc[i * na..(i + 1) * na], &mut rows, lo);
                    }
                })
            });
            return;
        }
        // Pieces of whole state chunks: values, policy rows and kernel entries.
        let kernel = crate::model::row_pieces(xi, p.row_ptr(), ns * na, STATE_CHUNK * na);
        let pieces: Vec<_> = out
            .chunks_mut(STATE_CHUNK)
            .zip(pi.chunks_mut(STATE_CHUNK * na))
            .zip(kernel)
            .map(|((oc, qc), (r0, _, xc))| {
                (r0 / na, oc, qc, KernelRows::window(p.row_ptr()[r0], xc))
            })
            .collect();
        pieces.into_par_iter().for_each(|(s0, oc, qc, mut rows)| {
            LOCAL.with(|cell| {
                let mut lo = cell.borrow_mut();
                let lo = &mut *lo;
                for (i, v) in oc.iter_mut().enumerate() {
                    *v = body(s0 + i, &mut qc[i * na..(i + 1) * na], &mut rows, lo);
                }
            })
        });
    }

    /// A kernel buffer for the operators: a copy of the nominal kernel, or none (an empty
    /// vector) for a nominal-only set, whose kernel is the nominal one whatever the values
    /// (the operators then read the nominal kernel and write each state's rows to scratch).
    pub fn kernel_buffer(&self) -> Vec<f64> {
        if self.set.is_nominal_only() {
            Vec::new()
        } else {
            self.set.nominal().values().to_vec()
        }
    }

    /// The kernel that a buffer of [`Self::kernel_buffer`] stands for.
    pub fn kernel_in<'k>(&'k self, xi: &'k [f64]) -> &'k [f64] {
        if self.no_buffer(xi) {
            self.set.nominal().values()
        } else {
            xi
        }
    }

    /// A buffer of [`Self::kernel_buffer`] as a kernel (the nominal one shared where none).
    pub fn kernel_of(&self, xi: Vec<f64>) -> Kernel {
        if self.no_buffer(&xi) {
            self.set.nominal().clone()
        } else {
            Kernel::new(self.set.pattern().clone(), xi)
        }
    }

    /// Whether `xi` is no buffer at all: empty for a set that holds the nominal kernel alone.
    fn no_buffer(&self, xi: &[f64]) -> bool {
        xi.is_empty() && self.set.pattern().nnz() > 0 && self.set.is_nominal_only()
    }

    /// State `s`'s rows as a window over `scratch` (for a nominal-only set without a buffer).
    fn state_scratch<'b>(&self, s: usize, scratch: &'b mut Vec<f64>) -> KernelRows<'b> {
        let (ptr, na) = (self.set.pattern().row_ptr(), self.n_actions());
        let (lo, hi) = (ptr[s * na], ptr[(s + 1) * na]);
        scratch.clear();
        scratch.resize(hi - lo, 0.0);
        KernelRows::window(lo, &mut scratch[..])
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
        let scratch_rows = self.no_buffer(xi);
        let mut scratch = Vec::new();
        let mut whole = KernelRows::whole(xi);
        for s in 0..self.n_states() {
            let mut state = |rows: &mut KernelRows<'_>| {
                self.optimal_state(
                    s,
                    v,
                    &ws.order,
                    &ws.neg,
                    &mut pi[s * na..(s + 1) * na],
                    rows,
                    &mut ws.local,
                )
            };
            let new = if scratch_rows {
                state(&mut self.state_scratch(s, &mut scratch))
            } else {
                state(&mut whole)
            };
            change = change.max((new - v[s]).abs());
            v[s] = new;
            ws.neg[s] = -new;
            ws.reorder(s, v, self.nature);
        }
        change
    }

    /// The expected cost of pair `r = (s, a)` under the kernel `ξ`: `c(s, a)` plus, where the
    /// state's rows have costs on their transitions, `Σ_k ξ_k c_k` over the row.
    fn pair_cost_under(&self, s: usize, r: usize, xi: &[f64]) -> f64 {
        let mut cr = self.cost[r];
        if let Some(e) = self.entry.as_ref().filter(|e| e.states[s]) {
            let ptr = self.set.pattern().row_ptr();
            cr += (ptr[r]..ptr[r + 1]).map(|k| xi[k] * e.cost[k]).sum::<f64>();
        }
        cr
    }

    /// One Jacobi sweep with the agent's policy and nature's kernel both fixed:
    /// `out = c_π + γ P_{π,ξ} v` (with costs on transitions where there are any).
    pub fn sweep_fixed(&self, pi: &[f64], xi: &[f64], v: &[f64], out: &mut [f64]) {
        let xi = self.kernel_in(xi);
        let p = self.set.pattern();
        let na = self.n_actions();
        let (ptr, cols, g) = (p.row_ptr(), p.cols(), self.gamma());
        let state = |s: usize| -> f64 {
            (0..na)
                .map(|a| {
                    let r = s * na + a;
                    if pi[r] == 0.0 {
                        return 0.0;
                    }
                    let next: f64 = (ptr[r]..ptr[r + 1])
                        .map(|k| xi[k] * v[cols[k] as usize])
                        .sum();
                    pi[r] * (self.pair_cost_under(s, r, xi) + g * next)
                })
                .sum()
        };
        for_row_chunks(out, |s0, o| {
            for (j, x) in o.iter_mut().enumerate() {
                *x = state(s0 + j);
            }
        });
    }

    /// `v = (I − γ P_{π,ξ})⁻¹ c_π`: the value of `π` under the fixed kernel `ξ` (set pattern).
    pub fn evaluate_fixed(
        &self,
        pi: &[f64],
        xi: &[f64],
        v: &mut [f64],
        lin: &mut LinearEval,
    ) -> Result<(), EvalError> {
        let xi = self.kernel_in(xi);
        let p = self.set.pattern();
        let (ns, na) = (self.n_states(), self.n_actions());
        lin.rhs.resize(ns, 0.0);
        for s in 0..ns {
            lin.rhs[s] = (0..na)
                .map(|a| {
                    let r = s * na + a;
                    pi[r] * self.pair_cost_under(s, r, xi)
                })
                .sum();
        }
        let m = PolicyMatrix {
            pattern: p,
            kernel: xi,
            pi,
            gamma: self.gamma(),
        };
        lin.workspace.prepare(&m, &lin.settings)?;
        lin.workspace.solve(&m, &lin.settings, false, &lin.rhs, v)?;
        Ok(())
    }

    /// [`Self::evaluate_policy`] from `v = 0` and the nominal kernel: the robust values of `π`,
    /// nature's worst kernel for it (set pattern), the last residual and how the evaluation
    /// ended.
    pub fn policy_values(
        &self,
        pi: &[f64],
        residual: f64,
        max_solves: usize,
        ws: &mut BellmanWorkspace,
        lin: &mut LinearEval,
    ) -> Result<PolicyValues, EvalError> {
        let mut v = vec![0.0; self.n_states()];
        let mut xi = self.kernel_buffer();
        let mut prev = vec![0.0; self.n_states()];
        let (_, r, status) = self.evaluate_policy_to(
            pi, &mut v, &mut xi, residual, max_solves, ws, lin, &mut prev,
        )?;
        Ok(PolicyValues {
            values: v,
            kernel: self.kernel_of(xi),
            responds_to: prev,
            residual: r,
            status,
        })
    }

    /// Nature's response to `v` for the policy `π` (set pattern): the kernel of one
    /// [`Self::bellman_policy`] step, from the nominal start. [`PolicyValues::kernel`] is this
    /// response to [`PolicyValues::responds_to`], bit for bit, so a caller may let the kernel
    /// go and build it again from those values (one sweep).
    pub fn respond(&self, pi: &[f64], v: &[f64], ws: &mut BellmanWorkspace) -> Kernel {
        let mut xi = self.kernel_buffer();
        let mut out = vec![0.0; self.n_states()];
        self.bellman_policy(pi, v, &mut out, &mut xi, ws);
        self.kernel_of(xi)
    }

    /// Robust evaluation of a fixed policy: the fixed point of `T_π`, by policy iteration for
    /// nature (respond to `v`, solve the linear system under that kernel, repeat), starting
    /// from `v`. Stops when `‖T_π v − v‖∞ ≤ residual`, or when two solves in a row fail to
    /// halve the residual (the linear solver's accuracy is reached: asking for more only
    /// repeats solves); returns the number of linear solves, the last residual and the status
    /// (`Converged`, `Stalled` at that accuracy, or `MaxIterations` after `max_solves`), with
    /// `v = T_π v` and nature's response in `xi`.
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
    ) -> Result<(usize, f64, crate::solve::Status), EvalError> {
        let mut prev = vec![0.0; self.n_states()];
        self.evaluate_policy_to(pi, v, xi, residual, max_solves, ws, lin, &mut prev)
    }

    /// [`Self::evaluate_policy`], leaving in `prev` the values that the last step responded
    /// to (`v = T_π prev`, `xi` nature's response to `prev`).
    #[allow(clippy::too_many_arguments)]
    fn evaluate_policy_to(
        &self,
        pi: &[f64],
        v: &mut [f64],
        xi: &mut [f64],
        residual: f64,
        max_solves: usize,
        ws: &mut BellmanWorkspace,
        lin: &mut LinearEval,
        prev: &mut [f64],
    ) -> Result<(usize, f64, crate::solve::Status), EvalError> {
        use crate::solve::Status;
        let tv = prev;
        let mut solves = 0;
        let (mut best, mut flat) = (f64::INFINITY, 0);
        // With the nominal kernel alone, every solve is the same linear system (the same
        // kernel, costs and policy, and the solvers do not start from `v`), so after the first
        // one its solution is reused: the same values, residuals and count, bit for bit.
        let mut fixed_solution: Option<Vec<f64>> = None;
        loop {
            self.bellman_policy(pi, v, tv, xi, ws);
            let r = sup_dist(tv, v);
            // `v` takes the step and `tv` keeps what it responded to.
            v.swap_with_slice(tv);
            if r <= residual {
                return Ok((solves, r, Status::Converged));
            }
            if solves >= max_solves {
                return Ok((solves, r, Status::MaxIterations));
            }
            if r > 0.5 * best {
                flat += 1;
                if flat >= 2 {
                    return Ok((solves, r, Status::Stalled));
                }
            } else {
                flat = 0;
            }
            best = best.min(r);
            match &fixed_solution {
                Some(x) => v.copy_from_slice(x),
                None => {
                    self.evaluate_fixed(pi, xi, v, lin)?;
                    if self.set.is_nominal_only() {
                        fixed_solution = Some(v.to_vec());
                    }
                }
            }
            solves += 1;
        }
    }
}

/// What [`RobustMdp::policy_values`] returns.
#[derive(Clone, Debug)]
pub struct PolicyValues {
    /// Robust values `v[s]` of the policy (internal cost sense).
    pub values: Vec<f64>,
    /// Nature's worst kernel for the policy, on the set's pattern (the nominal kernel itself,
    /// shared, for a nominal-only set).
    pub kernel: Kernel,
    /// The values that `kernel` is nature's response to (the last step's start): with
    /// [`RobustMdp::respond`] they give the kernel again, bit for bit.
    pub responds_to: Vec<f64>,
    /// The last residual `‖T_π v − v‖∞`.
    pub residual: f64,
    /// `Converged` (the residual asked for), `Stalled` (the linear solver's accuracy, above
    /// it) or `MaxIterations`.
    pub status: crate::solve::Status,
}

/// The objective over `v` (with the state order when there is one), or per entry.
fn objective<'o>(
    v: &'o [f64],
    order: &'o [u32],
    entry: Option<(&'o [f64], &'o [u32])>,
) -> Objective<'o> {
    match entry {
        Some((z, local)) => Objective::per_entry(z, local),
        None => Objective {
            v,
            order: (!order.is_empty()).then_some(order),
            cols: None,
        },
    }
}

/// Linear-solve state for [`RobustMdp::evaluate_fixed`].
#[derive(Default)]
pub struct LinearEval {
    /// Linear-solve settings.
    pub settings: LinearSettings,
    workspace: LinearWorkspace,
    rhs: Vec<f64>,
}

impl LinearEval {
    /// A fresh evaluator (its factorizations are built on first use).
    pub fn new(settings: LinearSettings) -> Self {
        LinearEval {
            settings,
            ..LinearEval::default()
        }
    }

    /// Frees the Krylov vectors kept between solves; results do not depend on it.
    pub fn release_krylov(&mut self) {
        self.workspace.release_krylov();
    }
}

/// Whether `a` and `b` hold the same bits entry by entry (and have one length).
pub(crate) fn same_bits(a: &[f64], b: &[f64]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

/// `max_i |a_i − b_i|`.
pub fn sup_dist(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ambiguity::{
        AmbiguitySet, KernelRows, NoAmbiguity, Objective, OracleScratch, Rectangularity,
    };
    use crate::eval::linear::{LinearSettings, LinearSolver};
    use crate::model::Kernel;

    /// [`NoAmbiguity`] that does not say it holds the nominal kernel alone, so that every
    /// evaluation re-solves its linear system.
    struct Unmarked(NoAmbiguity);

    impl AmbiguitySet for Unmarked {
        fn name(&self) -> &'static str {
            self.0.name()
        }
        fn nominal(&self) -> &Kernel {
            self.0.nominal()
        }
        fn project(&self, xi: &mut [f64]) {
            self.0.project(xi)
        }
        fn contains(&self, xi: &[f64], tol: f64) -> bool {
            self.0.contains(xi, tol)
        }
    }

    impl RectangularSet for Unmarked {
        fn rectangularity(&self) -> Rectangularity {
            self.0.rectangularity()
        }
        fn row_worst(
            &self,
            s: usize,
            a: usize,
            obj: Objective<'_>,
            xi: &mut KernelRows<'_>,
            sc: &mut OracleScratch,
        ) -> f64 {
            self.0.row_worst(s, a, obj, xi, sc)
        }
    }

    /// Reusing the one solve of a nominal-only set gives what solving again gives, bit for
    /// bit: values, kernel, residual, status and the count of solves, for every linear solver
    /// and residuals that end converged, stalled and at the solve limit.
    #[test]
    fn a_nominal_only_set_solves_once_with_the_same_result() {
        let mdp = crate::model::generators::garnet(60, 3, 5, 0.95, 4);
        let marked = NoAmbiguity::new(mdp.kernel().clone());
        let unmarked = Unmarked(NoAmbiguity::new(mdp.kernel().clone()));
        assert!(marked.is_nominal_only() && !unmarked.is_nominal_only());
        let pi: Vec<f64> = (0..60 * 3).map(|i| [0.2, 0.3, 0.5][i % 3]).collect();
        let solvers = [
            LinearSolver::Auto,
            LinearSolver::DenseLu,
            LinearSolver::SparseLu,
            LinearSolver::Krylov,
        ];
        for solver in solvers {
            for (residual, max_solves) in [(1e-6, 100), (0.0, 100), (0.0, 2)] {
                let run = |set: &dyn RectangularSet| {
                    let rm = RobustMdp::new(&mdp, set, Nature::Adversarial);
                    let mut lin = LinearEval::new(LinearSettings {
                        solver,
                        ..LinearSettings::default()
                    });
                    let mut v = vec![0.0; 60];
                    let mut xi = mdp.kernel().values().to_vec();
                    let out = rm
                        .evaluate_policy(
                            &pi,
                            &mut v,
                            &mut xi,
                            residual,
                            max_solves,
                            &mut BellmanWorkspace::default(),
                            &mut lin,
                        )
                        .expect("evaluates");
                    let bits = |x: &[f64]| x.iter().map(|a| a.to_bits()).collect::<Vec<_>>();
                    (out.0, out.1.to_bits(), out.2, bits(&v), bits(&xi))
                };
                let (a, b) = (run(&marked), run(&unmarked));
                assert_eq!(a, b, "{solver:?}, residual {residual}, {max_solves} solves");
                assert!(a.0 >= 1, "at least one solve");
            }
        }
    }

    /// A nominal-only set needs no kernel buffer: robust DP by every method and robust policy
    /// evaluation give, bit for bit, what the same set gives through a buffer (a copy of the
    /// set that does not say it is nominal-only), on one thread and on two (the parallel
    /// sweep), and the kernel they report is the nominal one itself, shared.
    #[test]
    fn a_nominal_only_set_needs_no_kernel_buffer() {
        use crate::solve::robust_dp::{self, DpMethod, DpSettings, MpiInner};
        let mdp = crate::model::generators::garnet(200, 3, 5, 0.95, 6);
        let marked = NoAmbiguity::new(mdp.kernel().clone());
        let unmarked = Unmarked(NoAmbiguity::new(mdp.kernel().clone()));
        let pi: Vec<f64> = (0..200 * 3).map(|i| [0.2, 0.3, 0.5][i % 3]).collect();
        let bits = |x: &[f64]| x.iter().map(|a| a.to_bits()).collect::<Vec<_>>();
        let methods = [
            (DpMethod::ValueIteration, MpiInner::default()),
            (DpMethod::GaussSeidel, MpiInner::default()),
            (DpMethod::ModifiedPolicyIteration, MpiInner::FixedNature),
            (DpMethod::ModifiedPolicyIteration, MpiInner::Adaptive),
            (DpMethod::PartialPolicyIteration, MpiInner::default()),
        ];
        for threads in [1, 2] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                for (method, mpi_inner) in methods {
                    let run = |set: &dyn RectangularSet| {
                        let rm = RobustMdp::new(&mdp, set, Nature::Adversarial);
                        let settings = DpSettings {
                            method,
                            mpi_inner,
                            tolerance: 1e-10,
                            ..DpSettings::default()
                        };
                        robust_dp::solve(rm, settings).expect("solves")
                    };
                    let (a, b) = (run(&marked), run(&unmarked));
                    let what = format!("{method:?} {mpi_inner:?}, {threads} thread(s)");
                    assert_eq!(a.status, crate::solve::Status::Converged, "{what}");
                    assert_eq!(bits(&a.values), bits(&b.values), "{what}");
                    assert_eq!(bits(&a.policy), bits(&b.policy), "{what}");
                    assert_eq!(bits(a.kernel.values()), bits(b.kernel.values()), "{what}");
                    assert_eq!((a.iterations, a.sweeps), (b.iterations, b.sweeps), "{what}");
                    assert!(
                        std::ptr::eq(a.kernel.values(), mdp.kernel().values()),
                        "{what}: shared"
                    );
                }
                let values = |set: &dyn RectangularSet| {
                    RobustMdp::new(&mdp, set, Nature::Adversarial)
                        .policy_values(
                            &pi,
                            1e-12,
                            100,
                            &mut BellmanWorkspace::default(),
                            &mut LinearEval::default(),
                        )
                        .expect("evaluates")
                };
                let (a, b) = (values(&marked), values(&unmarked));
                assert_eq!(bits(&a.values), bits(&b.values));
                assert_eq!(bits(a.kernel.values()), bits(b.kernel.values()));
                assert_eq!(a.residual.to_bits(), b.residual.to_bits());
                assert!(std::ptr::eq(a.kernel.values(), mdp.kernel().values()));
            });
        }
    }
}
