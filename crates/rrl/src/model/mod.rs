//! The tabular MDP (SPEC §1): validated data with sparse transition rows.
//!
//! A kernel is stored row by row in compressed form: row `s * n_actions + a` lists the next
//! states of `(s, a)` (sorted, distinct) and their probabilities. The list of next states is the
//! kernel's *pattern*; parameterizations and ambiguity sets work on the values over a pattern.

mod builder;
pub mod craam;
pub mod domains;
pub mod generators;
pub mod json;
pub mod npy;

use std::sync::Arc;

pub use builder::MdpBuilder;

/// Whether the model's numbers are costs (the agent minimizes) or rewards (the agent maximizes).
///
/// Internally rrl always minimizes a cost; a reward model is solved with cost = -reward and every
/// value is reported back in reward terms (SPEC §1).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Sense {
    /// Costs, minimized.
    Cost,
    /// Rewards, maximized (kept internally as negated costs).
    Reward,
}

impl Sense {
    /// Factor that maps a model-sense number to an internal cost and back (`±1`).
    pub fn sign(self) -> f64 {
        match self {
            Sense::Cost => 1.0,
            Sense::Reward => -1.0,
        }
    }
}

/// Errors found while building or validating a model. Each names the offending place.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ModelError {
    #[error("gamma = {0} is outside [0, 1)")]
    /// The discount factor is outside [0, 1).
    Gamma(f64),
    #[error("the model has no states")]
    /// The model has no states.
    NoStates,
    #[error("the model has no actions")]
    /// The model has no actions.
    NoActions,
    #[error("{what}: expected {expected} entries, got {got}")]
    /// `what`: expected `expected` entries, got `got`.
    Dimension {
        /// What was wrong in size.
        what: &'static str,
        /// How many were expected.
        expected: usize,
        /// How many were given.
        got: usize,
    },
    #[error("initial distribution: entry for state {state} is {value}, not a finite non-negative number")]
    /// Initial distribution: entry for state `state` is `value`, not a finite non-negative number.
    InitialEntry {
        /// The state.
        state: usize,
        /// The value given.
        value: f64,
    },
    #[error("initial distribution sums to {sum}, not 1")]
    /// Initial distribution sums to `sum`, not 1.
    InitialSum {
        /// The sum found.
        sum: f64,
    },
    #[error("transition (s={state}, a={action}) -> s'={next}: probability {value} is not a number in [0, 1]")]
    /// Transition (s=`state`, a=`action`) -> s'=`next`: probability `value` is negative or not finite.
    Probability {
        /// The state.
        state: usize,
        /// The action.
        action: usize,
        /// The next state.
        next: usize,
        /// The value given.
        value: f64,
    },
    #[error("row (s={state}, a={action}) sums to {sum}, not 1")]
    /// Row (s=`state`, a=`action`) sums to `sum`, not 1.
    RowSum {
        /// The state.
        state: usize,
        /// The action.
        action: usize,
        /// The sum found.
        sum: f64,
    },
    #[error("cost of (s={state}, a={action}) is {value}, not finite")]
    /// Cost of (s=`state`, a=`action`) is `value`, not finite.
    Cost {
        /// The state.
        state: usize,
        /// The action.
        action: usize,
        /// The value given.
        value: f64,
    },
    #[error("transition (s={state}, a={action}) -> s'={next}: {what} index out of range (the model has {limit})")]
    /// Transition (s=`state`, a=`action`) -> s'=`next`: `what` index out of range (the model has `limit`).
    Index {
        /// The state.
        state: usize,
        /// The action.
        action: usize,
        /// The next state.
        next: usize,
        /// Which index is out of range (state, action or next state).
        what: &'static str,
        /// How many there are.
        limit: usize,
    },
    #[error("transition (s={state}, a={action}) -> s'={next}: cost {value} is not finite")]
    /// Transition (s=`state`, a=`action`) -> s'=`next`: cost `value` is not finite.
    TransitionCost {
        /// The state.
        state: usize,
        /// The action.
        action: usize,
        /// The next state.
        next: usize,
        /// The value given.
        value: f64,
    },
    #[error("action mask: (s={state}, a={action}) is marked unavailable but has transitions")]
    /// Action mask: (s=`state`, a=`action`) is marked unavailable but has transitions.
    MaskedAction {
        /// The state.
        state: usize,
        /// The action.
        action: usize,
    },
    #[error("{0}")]
    /// The model is larger than rrl's limits or the machine's memory ([`limits`]).
    TooLarge(limits::TooLarge),
}

/// Limits on model sizes, checked before anything is allocated (so that a corrupt size or
/// index is an error, never an allocation failure).
///
/// - At most [`limits::MAX_STATES`] states and [`limits::MAX_PAIRS`] state-action pairs
///   (indices are stored as 32-bit integers).
/// - The memory a model needs (about [`limits::BYTES_PER_PAIR`] bytes per state-action pair
///   and [`limits::BYTES_PER_TRANSITION`] per transition while it is built) must fit in the
///   memory the machine has available (`MemAvailable` of `/proc/meminfo` on Linux; unchecked
///   where it is unknown), or in the limit set by [`limits::set_memory_limit`].
pub mod limits {
    use std::sync::atomic::{AtomicU64, Ordering};

    /// Most states a model may have.
    pub const MAX_STATES: usize = u32::MAX as usize;
    /// Most state-action pairs a model may have.
    pub const MAX_PAIRS: usize = u32::MAX as usize;
    /// Bytes a model needs per state-action pair (costs, row pointers, masks, policies).
    pub const BYTES_PER_PAIR: u64 = 64;
    /// Bytes a model needs per transition while it is built (the builder's list, the pattern,
    /// the values, costs on transitions).
    pub const BYTES_PER_TRANSITION: u64 = 48;

    static LIMIT: AtomicU64 = AtomicU64::new(0);

    /// Caps the memory a model may need at `bytes` (`None`: the machine's available memory).
    /// For embedding rrl (a sweep worker, a fuzzer) where less than the whole machine is
    /// meant for one model.
    pub fn set_memory_limit(bytes: Option<u64>) {
        LIMIT.store(bytes.unwrap_or(0), Ordering::Relaxed);
    }

    /// The memory a model may need: the limit set, else the machine's available memory, else
    /// `None` (unknown).
    pub fn memory_limit() -> Option<u64> {
        match LIMIT.load(Ordering::Relaxed) {
            0 => available_memory(),
            b => Some(b),
        }
    }

    fn available_memory() -> Option<u64> {
        let text = std::fs::read_to_string("/proc/meminfo").ok()?;
        let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
        let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
        Some(kib.saturating_mul(1024))
    }

    /// A model beyond the limits: what was asked and what is allowed.
    #[derive(Clone, Debug, PartialEq)]
    pub struct TooLarge {
        /// States asked for.
        pub states: u64,
        /// Actions asked for.
        pub actions: u64,
        /// Transitions asked for (0 where not yet known).
        pub transitions: u64,
        /// Why it is too large.
        pub reason: String,
    }

    impl std::fmt::Display for TooLarge {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            write!(
                f,
                "model too large: {} states × {} actions",
                self.states, self.actions
            )?;
            if self.transitions > 0 {
                write!(f, " and {} transitions", self.transitions)?;
            }
            write!(f, " {}", self.reason)
        }
    }

    const GIB: f64 = (1u64 << 30) as f64;

    /// Checks a model of `states × actions` with `transitions` transitions against the limits.
    pub fn check(states: u64, actions: u64, transitions: u64) -> Result<(), super::ModelError> {
        let too_large = |reason: String| {
            Err(super::ModelError::TooLarge(TooLarge {
                states,
                actions,
                transitions,
                reason,
            }))
        };
        if states > MAX_STATES as u64 {
            return too_large(format!("(at most {MAX_STATES} states)"));
        }
        let pairs = states.saturating_mul(actions);
        if pairs > MAX_PAIRS as u64 {
            return too_large(format!(
                "(at most {MAX_PAIRS} state-action pairs, asked {pairs})"
            ));
        }
        let bytes = pairs
            .saturating_mul(BYTES_PER_PAIR)
            .saturating_add(transitions.saturating_mul(BYTES_PER_TRANSITION));
        if let Some(limit) = memory_limit() {
            if bytes > limit {
                return too_large(format!(
                    "need about {:.1} GiB, {:.1} GiB available",
                    bytes as f64 / GIB,
                    limit as f64 / GIB
                ));
            }
        }
        Ok(())
    }
}

/// The sparsity pattern of a kernel: for every row `(s, a)`, its sorted, distinct next states.
#[derive(Debug)]
pub struct Pattern {
    n_states: usize,
    n_actions: usize,
    row_ptr: Vec<usize>,
    cols: Vec<u32>,
}

impl Pattern {
    /// A pattern from row pointers and columns; rows must be sorted and distinct.
    pub(crate) fn new(
        n_states: usize,
        n_actions: usize,
        row_ptr: Vec<usize>,
        cols: Vec<u32>,
    ) -> Self {
        debug_assert_eq!(row_ptr.len(), n_states * n_actions + 1);
        Pattern {
            n_states,
            n_actions,
            row_ptr,
            cols,
        }
    }

    /// The dense pattern: every next state in every row.
    pub fn dense(n_states: usize, n_actions: usize) -> Self {
        let rows = n_states * n_actions;
        let row_ptr = (0..=rows).map(|r| r * n_states).collect();
        let cols = (0..rows).flat_map(|_| 0..n_states as u32).collect();
        Pattern::new(n_states, n_actions, row_ptr, cols)
    }

    /// Number of states.
    pub fn n_states(&self) -> usize {
        self.n_states
    }
    /// Number of actions.
    pub fn n_actions(&self) -> usize {
        self.n_actions
    }
    /// Number of stored entries (over all rows).
    pub fn nnz(&self) -> usize {
        self.cols.len()
    }
    /// Range of entries of row `(s, a)`.
    #[inline]
    pub fn row(&self, s: usize, a: usize) -> std::ops::Range<usize> {
        let r = s * self.n_actions + a;
        self.row_ptr[r]..self.row_ptr[r + 1]
    }
    /// Range of entries of all rows of state `s`.
    #[inline]
    pub fn state_rows(&self, s: usize) -> std::ops::Range<usize> {
        self.row_ptr[s * self.n_actions]..self.row_ptr[(s + 1) * self.n_actions]
    }
    #[inline]
    /// Row `r`'s entries are `row_ptr[r]..row_ptr[r + 1]`.
    pub fn row_ptr(&self) -> &[usize] {
        &self.row_ptr
    }
    /// Next state of every entry.
    #[inline]
    pub fn cols(&self) -> &[u32] {
        &self.cols
    }
    /// Position of `next` in row `(s, a)`, if the pattern has it.
    pub fn find(&self, s: usize, a: usize, next: usize) -> Option<usize> {
        let range = self.row(s, a);
        self.cols[range.clone()]
            .binary_search(&(next as u32))
            .ok()
            .map(|i| range.start + i)
    }
}

/// Splits `out` (one entry per entry of the rows `ptr[r]..ptr[r + 1]`) into pieces of `chunk`
/// whole rows, so that each piece can be written in parallel: `(first_row, end_row, entries)`.
/// The pieces depend only on `chunk`, never on the thread count.
pub(crate) fn row_pieces<'o, T>(
    out: &'o mut [T],
    ptr: &[usize],
    rows: usize,
    chunk: usize,
) -> Vec<(usize, usize, &'o mut [T])> {
    let mut pieces = Vec::with_capacity(rows.div_ceil(chunk.max(1)));
    let mut rest = out;
    let mut r0 = 0;
    while r0 < rows {
        let r1 = (r0 + chunk.max(1)).min(rows);
        let (head, tail) = rest.split_at_mut(ptr[r1] - ptr[r0]);
        pieces.push((r0, r1, head));
        rest = tail;
        r0 = r1;
    }
    pieces
}

/// A transition kernel: probabilities over a shared [`Pattern`]. Clones share the values (a
/// set's nominal kernel is the model's own); [`Self::values_mut`] copies them first if shared.
#[derive(Clone, Debug)]
pub struct Kernel {
    pattern: Arc<Pattern>,
    values: Arc<Vec<f64>>,
}

impl Kernel {
    /// A kernel with `values` over `pattern` (not checked; see [`Mdp`] for validated models).
    pub fn new(pattern: Arc<Pattern>, values: Vec<f64>) -> Self {
        assert_eq!(
            pattern.nnz(),
            values.len(),
            "kernel values must match the pattern"
        );
        Kernel {
            pattern,
            values: Arc::new(values),
        }
    }
    /// The pattern (next states of each pair).
    pub fn pattern(&self) -> &Arc<Pattern> {
        &self.pattern
    }
    /// The values over the pattern.
    pub fn values(&self) -> &[f64] {
        &self.values
    }
    /// The values over the pattern, to change in place.
    pub fn values_mut(&mut self) -> &mut [f64] {
        Arc::make_mut(&mut self.values).as_mut_slice()
    }
    /// The values over the pattern, owned (copied only where another kernel shares them).
    pub fn into_values(self) -> Vec<f64> {
        Arc::unwrap_or_clone(self.values)
    }
    /// `p(next | s, a)`, zero off the pattern.
    pub fn prob(&self, s: usize, a: usize, next: usize) -> f64 {
        self.pattern
            .find(s, a, next)
            .map_or(0.0, |k| self.values[k])
    }
    /// The kernel as a dense array `[s][a][s']`, flattened.
    pub fn to_dense(&self) -> Vec<f64> {
        let (ns, na) = (self.pattern.n_states, self.pattern.n_actions);
        let mut out = vec![0.0; ns * na * ns];
        for s in 0..ns {
            for a in 0..na {
                for k in self.pattern.row(s, a) {
                    out[(s * na + a) * ns + self.pattern.cols[k] as usize] += self.values[k];
                }
            }
        }
        out
    }
    /// The same kernel on a larger pattern (zeros where the old one had no entry).
    pub fn on_pattern(&self, pattern: Arc<Pattern>) -> Kernel {
        let mut values = vec![0.0; pattern.nnz()];
        let p = &self.pattern;
        for s in 0..p.n_states {
            for a in 0..p.n_actions {
                for k in p.row(s, a) {
                    let j = pattern
                        .find(s, a, p.cols[k] as usize)
                        .expect("target pattern must contain the kernel's pattern");
                    values[j] = self.values[k];
                }
            }
        }
        Kernel::new(pattern, values)
    }
}

/// `available[s * n_actions + a]`; empty: every action everywhere.
#[derive(Clone, Debug, Default)]
pub struct ActionMask(Arc<Vec<bool>>);

impl ActionMask {
    /// A mask from `available[s·A + a]`.
    pub fn new(available: Arc<Vec<bool>>) -> Self {
        ActionMask(available)
    }
    #[inline]
    /// Whether entry `i` (pair `s·A + a`) is offered.
    pub fn allows(&self, i: usize) -> bool {
        self.0.is_empty() || self.0[i]
    }
    /// Whether every action is offered in every state.
    pub fn is_full(&self) -> bool {
        self.0.is_empty()
    }
    /// Offered actions of state `s`.
    pub fn count(&self, s: usize, na: usize) -> usize {
        (0..na).filter(|&a| self.allows(s * na + a)).count()
    }
    /// The uniform policy over the offered actions.
    pub fn uniform(&self, shape: crate::utility::Shape) -> Vec<f64> {
        let na = shape.n_actions;
        let mut pi = vec![0.0; shape.len()];
        for s in 0..shape.n_states {
            let n = self.count(s, na).max(1) as f64;
            for a in 0..na {
                if self.allows(s * na + a) {
                    pi[s * na + a] = 1.0 / n;
                }
            }
        }
        pi
    }
}

/// Costs on transitions `c(s, a, s')` over a pattern, in the internal cost sense (SPEC §1).
///
/// Under a kernel `ξ` the cost of `(s, a)` is `c_ξ(s,a) = Σ_{s'} ξ(s,a,s') c(s,a,s')`; a next
/// state that the pattern does not list costs 0.
#[derive(Clone, Debug)]
pub struct TransitionCost {
    pattern: Arc<Pattern>,
    values: Arc<Vec<f64>>,
}

impl TransitionCost {
    /// Costs `values` over the entries of `pattern`.
    pub fn new(pattern: Arc<Pattern>, values: Vec<f64>) -> Self {
        assert_eq!(pattern.nnz(), values.len(), "costs must match the pattern");
        TransitionCost {
            pattern,
            values: Arc::new(values),
        }
    }
    /// The pattern (next states of each pair).
    pub fn pattern(&self) -> &Arc<Pattern> {
        &self.pattern
    }
    /// `c(s, a, s')` for every entry of the pattern.
    pub fn values(&self) -> &[f64] {
        &self.values
    }
    /// `w · c`.
    pub fn scaled(&self, w: f64) -> TransitionCost {
        TransitionCost {
            pattern: self.pattern.clone(),
            values: Arc::new(self.values.iter().map(|c| w * c).collect()),
        }
    }
    /// `self + w · other` (same pattern, or `None`).
    pub fn add_scaled(&self, w: f64, other: &TransitionCost) -> Option<TransitionCost> {
        if !Arc::ptr_eq(&self.pattern, &other.pattern) && self.pattern.cols != other.pattern.cols {
            return None;
        }
        let values = self
            .values
            .iter()
            .zip(other.values.iter())
            .map(|(a, b)| a + w * b)
            .collect();
        Some(TransitionCost {
            pattern: self.pattern.clone(),
            values: Arc::new(values),
        })
    }
    /// Whether `p` is this pattern (the same object or the same entries).
    pub fn is_on(&self, p: &Pattern) -> bool {
        std::ptr::eq(p, &*self.pattern)
            || (p.row_ptr == self.pattern.row_ptr && p.cols == self.pattern.cols)
    }
    /// The costs over the entries of another pattern (0 where this one has no entry).
    pub fn on_pattern(&self, p: &Pattern) -> Vec<f64> {
        if self.is_on(p) {
            return self.values.to_vec();
        }
        let mut out = vec![0.0; p.nnz()];
        let q = &self.pattern;
        for s in 0..q.n_states.min(p.n_states) {
            for a in 0..q.n_actions.min(p.n_actions) {
                for k in q.row(s, a) {
                    if let Some(j) = p.find(s, a, q.cols[k] as usize) {
                        out[j] = self.values[k];
                    }
                }
            }
        }
        out
    }
    /// `out[s * n_actions + a] = Σ_k ξ_k c_k` over row `(s, a)` of `p`, for costs `c` already
    /// on `p` (from [`Self::on_pattern`]).
    pub fn expected(p: &Pattern, costs: &[f64], xi: &[f64], out: &mut [f64]) {
        let ptr = p.row_ptr();
        for (r, o) in out.iter_mut().enumerate() {
            *o = (ptr[r]..ptr[r + 1]).map(|k| xi[k] * costs[k]).sum();
        }
    }
}

/// Dense costs for [`Mdp::from_arrays`], in the model's sense.
#[derive(Clone, Copy, Debug)]
pub enum DenseCost<'a> {
    /// `c[s][a]`, the same for every next state.
    PerPair(&'a [f64]),
    /// `c[s][a][s']`.
    PerTransition(&'a [f64]),
}

/// A validated tabular MDP (SPEC §1).
#[derive(Clone, Debug)]
pub struct Mdp {
    gamma: f64,
    initial: Vec<f64>,
    kernel: Kernel,
    /// Internal cost (model sense applied), `[s][a]`: under the nominal kernel when the costs
    /// sit on the transitions.
    cost: Vec<f64>,
    /// Internal costs `c(s, a, s')` on the kernel's pattern, where the source has them.
    transition_cost: Option<TransitionCost>,
    /// `available[s * n_actions + a]`; empty when every state offers every action.
    available: Arc<Vec<bool>>,
    sense: Sense,
}

impl Mdp {
    /// Builds an MDP from dense arrays: `transitions[s][a][s']` and `costs[s][a]` flattened, the
    /// numbers in `costs` read in the model's `sense`. Positive probabilities form the pattern.
    pub fn from_dense(
        n_states: usize,
        n_actions: usize,
        gamma: f64,
        initial: Vec<f64>,
        transitions: &[f64],
        costs: &[f64],
        sense: Sense,
    ) -> Result<Mdp, ModelError> {
        Mdp::from_arrays(
            n_states,
            n_actions,
            gamma,
            initial,
            transitions,
            DenseCost::PerPair(costs),
            None,
            sense,
        )
    }

    /// [`Self::from_dense`] with costs per pair `[s][a]` or per transition `[s][a][s']`, and an
    /// optional availability mask `[s][a]` (an unavailable action must have an all-zero row;
    /// without a mask a row of zeros is an error).
    #[allow(clippy::too_many_arguments)]
    pub fn from_arrays(
        n_states: usize,
        n_actions: usize,
        gamma: f64,
        initial: Vec<f64>,
        transitions: &[f64],
        costs: DenseCost<'_>,
        available: Option<&[bool]>,
        sense: Sense,
    ) -> Result<Mdp, ModelError> {
        let (ns, na) = (n_states, n_actions);
        let dim = |what, expected: usize, got: usize| {
            if expected == got {
                Ok(())
            } else {
                Err(ModelError::Dimension {
                    what,
                    expected,
                    got,
                })
            }
        };
        dim("transitions", ns * na * ns, transitions.len())?;
        match costs {
            DenseCost::PerPair(c) => dim("costs", ns * na, c.len())?,
            DenseCost::PerTransition(c) => dim("costs", ns * na * ns, c.len())?,
        }
        if let Some(m) = available {
            dim("available", ns * na, m.len())?;
        }
        let mut b = MdpBuilder::new(ns, na, sense);
        for s in 0..ns {
            for a in 0..na {
                let r = s * na + a;
                if available.is_some_and(|m| !m[r]) {
                    b.mark_unavailable(s, a);
                    for t in 0..ns {
                        if transitions[r * ns + t] != 0.0 {
                            b.add_transition(s, a, t, transitions[r * ns + t]);
                        }
                    }
                    continue;
                }
                match costs {
                    DenseCost::PerPair(c) => {
                        b.set_cost(s, a, c[r]);
                        for t in 0..ns {
                            let p = transitions[r * ns + t];
                            if p != 0.0 {
                                b.add_transition(s, a, t, p);
                            }
                        }
                    }
                    DenseCost::PerTransition(c) => {
                        b.set_cost(s, a, 0.0);
                        for t in 0..ns {
                            let p = transitions[r * ns + t];
                            if p != 0.0 {
                                b.add_transition_with_cost(s, a, t, p, c[r * ns + t]);
                            }
                        }
                    }
                }
            }
        }
        b.gamma(gamma).initial(initial).build()
    }

    /// Number of states.
    pub fn n_states(&self) -> usize {
        self.kernel.pattern.n_states
    }
    /// Number of actions.
    pub fn n_actions(&self) -> usize {
        self.kernel.pattern.n_actions
    }
    /// Discount factor γ.
    pub fn gamma(&self) -> f64 {
        self.gamma
    }
    /// Initial distribution ρ.
    pub fn initial(&self) -> &[f64] {
        &self.initial
    }
    /// The nominal kernel `ξ⁰`.
    pub fn kernel(&self) -> &Kernel {
        &self.kernel
    }
    /// Internal cost `c(s, a)` (for a reward model: minus the reward), flattened `[s][a]`.
    /// Where the costs sit on the transitions this is their expectation under the nominal
    /// kernel; [`Self::transition_cost`] has the costs themselves.
    pub fn cost(&self) -> &[f64] {
        &self.cost
    }
    /// Internal costs `c(s, a, s')` on the kernel's pattern, where the source gave costs on
    /// transitions (CRAAM rows, `(S, A, S)` arrays, the domains); `None` when `c` depends on
    /// `(s, a)` only.
    pub fn transition_cost(&self) -> Option<&TransitionCost> {
        self.transition_cost.as_ref()
    }
    /// Dense arrays for writers, in the model's sense: `P[s][a][s']` (rows of actions a state
    /// does not offer are zero), the costs (`[s][a][s']` where they sit on the transitions,
    /// else `[s][a]`), and the mask `[s][a]` when some state offers a subset.
    pub fn to_dense_arrays(&self) -> (Vec<f64>, Vec<f64>, Option<Vec<bool>>) {
        let (ns, na) = (self.n_states(), self.n_actions());
        let mut p = self.kernel.to_dense();
        let costs = match &self.transition_cost {
            Some(tc) => {
                let mut c = vec![0.0; ns * na * ns];
                let pat = &self.kernel.pattern;
                for r in 0..ns * na {
                    for k in pat.row_ptr[r]..pat.row_ptr[r + 1] {
                        c[r * ns + pat.cols[k] as usize] = self.to_model_sense(tc.values()[k]);
                    }
                }
                c
            }
            None => self.cost.iter().map(|&x| self.to_model_sense(x)).collect(),
        };
        let mask = (!self.available.is_empty()).then(|| self.available.to_vec());
        if let Some(m) = &mask {
            for r in 0..ns * na {
                if !m[r] {
                    p[r * ns..(r + 1) * ns].fill(0.0);
                }
            }
        }
        (p, costs, mask)
    }
    /// Whether state `s` offers action `a` (SPEC §1: a state may offer a subset).
    #[inline]
    pub fn is_available(&self, s: usize, a: usize) -> bool {
        self.available.is_empty() || self.available[s * self.n_actions() + a]
    }
    /// The availability mask `[s][a]` (empty: every action everywhere).
    pub fn available(&self) -> &Arc<Vec<bool>> {
        &self.available
    }
    /// The availability mask as an [`ActionMask`].
    pub fn action_mask(&self) -> ActionMask {
        ActionMask::new(self.available.clone())
    }
    /// Cost or reward sense.
    pub fn sense(&self) -> Sense {
        self.sense
    }
    /// Maps an internal cost-sense number (value, objective, bound) to the model's sense.
    pub fn to_model_sense(&self, x: f64) -> f64 {
        self.sense.sign() * x
    }
    /// A copy with another discount factor.
    pub fn with_gamma(&self, gamma: f64) -> Result<Mdp, ModelError> {
        check_gamma(gamma)?;
        Ok(Mdp {
            gamma,
            ..self.clone()
        })
    }
    /// A copy with another internal cost `c(s, a)` (cost sense, flattened `[s][a]`, the same
    /// for every next state), e.g. a utility's pseudo-cost for a linear oracle.
    pub fn with_cost(&self, cost: Vec<f64>) -> Result<Mdp, ModelError> {
        if cost.len() != self.cost.len() {
            return Err(ModelError::Dimension {
                what: "costs",
                expected: self.cost.len(),
                got: cost.len(),
            });
        }
        Ok(Mdp {
            cost,
            transition_cost: None,
            ..self.clone()
        })
    }
    /// A copy with another initial distribution.
    pub fn with_initial(&self, initial: Vec<f64>) -> Result<Mdp, ModelError> {
        check_initial(&initial, self.n_states())?;
        Ok(Mdp {
            initial,
            ..self.clone()
        })
    }
}

pub(crate) fn check_gamma(gamma: f64) -> Result<(), ModelError> {
    if (0.0..1.0).contains(&gamma) {
        Ok(())
    } else {
        Err(ModelError::Gamma(gamma))
    }
}

pub(crate) fn check_initial(initial: &[f64], n_states: usize) -> Result<(), ModelError> {
    if initial.len() != n_states {
        return Err(ModelError::Dimension {
            what: "initial distribution",
            expected: n_states,
            got: initial.len(),
        });
    }
    for (state, &value) in initial.iter().enumerate() {
        if !(value.is_finite() && value >= 0.0) {
            return Err(ModelError::InitialEntry { state, value });
        }
    }
    let sum: f64 = initial.iter().sum();
    if (sum - 1.0).abs() > 1e-9 {
        return Err(ModelError::InitialSum { sum });
    }
    Ok(())
}
