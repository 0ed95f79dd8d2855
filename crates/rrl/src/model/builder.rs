//! Building an [`Mdp`] from row lists, with validation that names the offending place.

use std::sync::Arc;

use super::{check_gamma, check_initial, Kernel, Mdp, ModelError, Pattern, Sense, TransitionCost};

/// The transitions as given, in the order given: parallel lists of next states and
/// probabilities (12 bytes a transition: a 100,000-state model's 4 million transitions take
/// 48 MB until it is built), the pairs they belong to as runs (one run per pair for a source
/// that adds pair by pair), and their costs, kept only once some transition comes with one.
/// Whether a transition came with a cost is kept apart, in [`MdpBuilder::with_cost`].
#[derive(Clone, Debug, Default)]
struct Added {
    next: Vec<u32>,
    p: Vec<f64>,
    /// `(pair s·A + a, first transition)`: the transitions from each run's first to the
    /// next run's belong to its pair.
    runs: Vec<(u32, usize)>,
    /// Each transition's cost where the source gave one (else 0); empty while none was given.
    cost: Vec<f64>,
}

impl Added {
    fn len(&self) -> usize {
        self.next.len()
    }

    fn reserve_exact(&mut self, additional: usize) {
        self.next.reserve_exact(additional);
        self.p.reserve_exact(additional);
    }

    fn push(&mut self, r: usize, next: usize, p: f64, cost: Option<f64>) {
        let i = self.len();
        if self.runs.last().is_none_or(|&(row, _)| row as usize != r) {
            self.runs.push((r as u32, i));
        }
        self.next.push(next as u32);
        self.p.push(p);
        if let Some(c) = cost {
            if self.cost.is_empty() {
                self.cost.reserve_exact(self.next.capacity());
            }
            self.cost.resize(i, 0.0);
            self.cost.push(c);
        }
    }

    fn cost(&self, i: usize) -> f64 {
        self.cost.get(i).copied().unwrap_or(0.0)
    }

    /// Each run as `(pair, transitions)`.
    fn runs(&self) -> impl Iterator<Item = (usize, std::ops::Range<usize>)> + '_ {
        let ends = self
            .runs
            .iter()
            .skip(1)
            .map(|&(_, i)| i)
            .chain([self.len()]);
        self.runs
            .iter()
            .zip(ends)
            .map(|(&(r, i0), i1)| (r as usize, i0..i1))
    }
}

/// One transition as given, for merging a pair's row.
#[derive(Clone, Copy, Debug)]
struct Given {
    next: u32,
    p: f64,
    cost: f64,
}

/// A next state of a row with its transitions as given merged: the summed probability, and
/// `Σ p·c`, `Σ c` and the count of those given with a cost.
struct Merged {
    next: usize,
    p: f64,
    pc: f64,
    c_sum: f64,
    n: u32,
}

/// Collects transitions row by row, then validates them into an [`Mdp`].
///
/// Numbers are read in the model's sense (a reward model takes rewards). Repeated
/// `(s, a, s')` entries add up (their costs are averaged by probability). Costs on transitions
/// (`add_transition_with_cost`) are kept per transition (SPEC §1: under a kernel `ξ` the cost
/// of `(s, a)` is `Σ_{s'} ξ(s,a,s') c(s,a,s')`), and [`Mdp::cost`] holds their nominal
/// expectation; a cost set with `set_cost` applies to every next state. A state that never
/// appears becomes absorbing with zero cost; a state that lists some actions offers only those
/// (the others are unavailable: a zero-cost self-loop that no policy may use).
#[derive(Clone, Debug)]
pub struct MdpBuilder {
    n_states: usize,
    n_actions: usize,
    sense: Sense,
    gamma: f64,
    initial: Option<Vec<f64>>,
    row_tolerance: f64,
    /// The transitions as given, in the order given; a next state given several times in a
    /// row gets the sum of its probabilities and, from `Σ p · c`, `Σ c` and the count, its cost
    /// (a transition given once keeps its cost exactly; repeats average by probability).
    added: Added,
    /// Bit `i` set: transition `i` of `added` came with a cost.
    with_cost: Vec<u64>,
    cost: Vec<f64>,
    /// Whether some transition carries a nonzero cost of its own.
    has_transition_cost: bool,
    declared: Vec<bool>,
    /// Actions marked unavailable by the source (a mask), which must then have no transitions.
    masked: Vec<bool>,
    index_error: Option<ModelError>,
}

impl MdpBuilder {
    /// An empty model of `n_states × n_actions` in the given sense.
    ///
    /// Sizes beyond [`super::limits`] allocate nothing: every transition added is then set
    /// aside and [`Self::build`] reports the size.
    pub fn new(n_states: usize, n_actions: usize, sense: Sense) -> Self {
        let size_error = super::limits::check(n_states as u64, n_actions as u64, 0).err();
        Self::allocate(n_states, n_actions, sense, size_error)
    }

    /// An empty model of `n_states × n_actions` with room for `transitions` transitions, or
    /// the size error of [`super::limits`] (checked once, before anything is allocated): for
    /// sources that know their size.
    pub fn with_capacity(
        n_states: usize,
        n_actions: usize,
        sense: Sense,
        transitions: u64,
    ) -> Result<Self, ModelError> {
        super::limits::check(n_states as u64, n_actions as u64, transitions)?;
        let mut b = Self::allocate(n_states, n_actions, sense, None);
        b.added.reserve_exact(transitions as usize);
        Ok(b)
    }

    /// The builder's arrays, or none where `size_error` says the model is too large.
    fn allocate(
        n_states: usize,
        n_actions: usize,
        sense: Sense,
        size_error: Option<ModelError>,
    ) -> Self {
        let pairs = if size_error.is_some() {
            0
        } else {
            n_states * n_actions
        };
        MdpBuilder {
            n_states,
            n_actions,
            sense,
            gamma: 0.95,
            initial: None,
            row_tolerance: 1e-9,
            added: Added::default(),
            with_cost: Vec::new(),
            cost: vec![0.0; pairs],
            has_transition_cost: false,
            declared: vec![false; pairs],
            masked: vec![false; pairs],
            index_error: size_error,
        }
    }

    /// Room for `additional` more transitions (a source that knows its size avoids regrowing
    /// the list while it adds them). A size beyond [`super::limits`] reserves nothing and
    /// [`Self::build`] reports it.
    pub fn reserve(&mut self, additional: usize) -> &mut Self {
        if self.index_error.is_some() {
            return self;
        }
        let total = (self.added.len() as u64).saturating_add(additional as u64);
        match super::limits::check(self.n_states as u64, self.n_actions as u64, total) {
            Ok(()) => self.added.reserve_exact(additional),
            Err(e) => self.index_error = Some(e),
        }
        self
    }

    fn push(&mut self, r: usize, next: usize, p: f64, cost: Option<f64>) {
        let i = self.added.len();
        if cost.is_some() {
            if self.with_cost.len() <= i / 64 {
                self.with_cost.resize(i / 64 + 1, 0);
            }
            self.with_cost[i / 64] |= 1 << (i % 64);
        }
        self.added.push(r, next, p, cost);
    }

    fn has_cost(&self, i: usize) -> bool {
        self.with_cost
            .get(i / 64)
            .is_some_and(|w| w & (1 << (i % 64)) != 0)
    }

    /// Discount factor (default 0.95).
    pub fn gamma(mut self, gamma: f64) -> Self {
        self.gamma = gamma;
        self
    }
    /// Initial distribution (default uniform).
    pub fn initial(mut self, initial: Vec<f64>) -> Self {
        self.initial = Some(initial);
        self
    }
    /// Relative tolerance on row sums (default 1e-9).
    pub fn row_tolerance(mut self, tol: f64) -> Self {
        self.row_tolerance = tol;
        self
    }

    fn slot(&mut self, s: usize, a: usize, next: usize) -> Option<usize> {
        if self.declared.len() != self.n_states.saturating_mul(self.n_actions) {
            // Too large: nothing was allocated, and build reports why.
            return None;
        }
        let bad = if s >= self.n_states {
            Some(("state", self.n_states))
        } else if a >= self.n_actions {
            Some(("action", self.n_actions))
        } else if next >= self.n_states {
            Some(("next state", self.n_states))
        } else {
            None
        };
        if let Some((what, limit)) = bad {
            self.index_error.get_or_insert(ModelError::Index {
                state: s,
                action: a,
                next,
                what,
                limit,
            });
            return None;
        }
        let r = s * self.n_actions + a;
        self.declared[r] = true;
        Some(r)
    }

    /// Adds probability `p` to the transition `(s, a) -> next`.
    pub fn add_transition(&mut self, s: usize, a: usize, next: usize, p: f64) -> &mut Self {
        if let Some(r) = self.slot(s, a, next) {
            self.push(r, next, p, None);
        }
        self
    }

    /// Adds a transition with a cost (or reward) on it; the row's cost becomes the expectation.
    pub fn add_transition_with_cost(
        &mut self,
        s: usize,
        a: usize,
        next: usize,
        p: f64,
        c: f64,
    ) -> &mut Self {
        if let Some(r) = self.slot(s, a, next) {
            self.push(r, next, p, Some(c));
            if c != 0.0 {
                self.has_transition_cost = true;
            }
        }
        self
    }

    /// Marks action `a` unavailable in state `s` (an availability mask from the source). The
    /// action must then have no transitions; a state whose actions are all unavailable is
    /// absorbing with zero cost.
    pub fn mark_unavailable(&mut self, s: usize, a: usize) -> &mut Self {
        if self.masked.len() != self.n_states.saturating_mul(self.n_actions) {
            // Too large: nothing was allocated, and build reports why.
        } else if s < self.n_states && a < self.n_actions {
            self.masked[s * self.n_actions + a] = true;
        } else {
            self.index_error.get_or_insert(ModelError::Index {
                state: s,
                action: a,
                next: 0,
                what: if s >= self.n_states {
                    "state"
                } else {
                    "action"
                },
                limit: if s >= self.n_states {
                    self.n_states
                } else {
                    self.n_actions
                },
            });
        }
        self
    }

    /// Sets the cost (or reward) of `(s, a)`.
    pub fn set_cost(&mut self, s: usize, a: usize, c: f64) -> &mut Self {
        if let Some(r) = self.slot(s, a, 0) {
            self.cost[r] = c;
        }
        self
    }

    /// Checks and builds the model.
    pub fn build(&self) -> Result<Mdp, ModelError> {
        let (ns, na) = (self.n_states, self.n_actions);
        if ns == 0 {
            return Err(ModelError::NoStates);
        }
        if na == 0 {
            return Err(ModelError::NoActions);
        }
        if let Some(e) = &self.index_error {
            return Err(e.clone());
        }
        check_gamma(self.gamma)?;
        let initial = self
            .initial
            .clone()
            .unwrap_or_else(|| vec![1.0 / ns as f64; ns]);
        check_initial(&initial, ns)?;

        // Each pair's transitions: their offsets by counting, and their order in `added`
        // where the source did not give them pair by pair (a stable order: repeats add up in
        // the order given).
        let pairs = ns * na;
        let mut first = vec![0usize; pairs + 1];
        for (r, run) in self.added.runs() {
            first[r + 1] += run.len();
        }
        for r in 0..pairs {
            first[r + 1] += first[r];
        }
        let in_order = self.added.runs.is_sorted_by(|x, y| x.0 < y.0);
        let order: Option<Vec<usize>> = if in_order {
            None
        } else {
            let mut fill = first.clone();
            let mut o = vec![0; self.added.len()];
            for (r, run) in self.added.runs() {
                for i in run {
                    o[fill[r]] = i;
                    fill[r] += 1;
                }
            }
            Some(o)
        };
        // At most one entry per transition given, or one self-loop for a pair without any.
        let room: usize = (0..pairs).map(|r| (first[r + 1] - first[r]).max(1)).sum();
        let mut row_ptr = Vec::with_capacity(pairs + 1);
        row_ptr.push(0);
        let mut cols = Vec::with_capacity(room);
        let mut values = Vec::with_capacity(room);
        let mut entry_cost = Vec::with_capacity(if self.has_transition_cost { room } else { 0 });
        let mut given: Vec<(Given, bool)> = Vec::new();
        let mut merged: Vec<Merged> = Vec::new();
        let mut cost = vec![0.0; ns * na];
        let mut available = vec![true; ns * na];
        let mut partial = false;
        let sign = self.sense.sign();
        for s in 0..ns {
            for a in 0..na {
                let r = s * na + a;
                if self.masked[r] && first[r + 1] > first[r] {
                    return Err(ModelError::MaskedAction {
                        state: s,
                        action: a,
                    });
                }
            }
            let rows: Vec<bool> = (s * na..(s + 1) * na)
                .map(|r| self.declared[r] && !self.masked[r])
                .collect();
            let absorbing = rows.iter().all(|d| !d);
            for a in 0..na {
                let r = s * na + a;
                if absorbing || !rows[a] {
                    // Absorbing state, or an action this state does not offer: a zero-cost
                    // self-loop (which no policy may use unless the whole state is absorbing).
                    if !absorbing {
                        available[r] = false;
                        partial = true;
                    }
                    cols.push(s as u32);
                    values.push(1.0);
                    if self.has_transition_cost {
                        entry_cost.push(0.0);
                    }
                    row_ptr.push(cols.len());
                    continue;
                }
                if !self.cost[r].is_finite() {
                    return Err(ModelError::Cost {
                        state: s,
                        action: a,
                        value: self.cost[r],
                    });
                }
                let start = values.len();
                let mut sum = 0.0;
                let mut tsum = 0.0;
                // Repeated next states add up in the order given (a stable sort keeps it).
                given.clear();
                given.extend((first[r]..first[r + 1]).map(|j| {
                    let i = order.as_ref().map_or(j, |o| o[j]);
                    let e = Given {
                        next: self.added.next[i],
                        p: self.added.p[i],
                        cost: self.added.cost(i),
                    };
                    (e, self.has_cost(i))
                }));
                if !given.is_sorted_by_key(|e| e.0.next) {
                    given.sort_by_key(|e| e.0.next);
                }
                merged.clear();
                for &(e, with_cost) in &given {
                    let next = e.next as usize;
                    // Each entry as given: repeats add up, so a valid sum proves nothing
                    // (-0.5 and 1.5). Non-negative entries that sum to 1 are each at most 1.
                    if !(e.p.is_finite() && e.p >= 0.0) {
                        return Err(ModelError::Probability {
                            state: s,
                            action: a,
                            next,
                            value: e.p,
                        });
                    }
                    if merged.last().is_none_or(|m| m.next != next) {
                        merged.push(Merged {
                            next,
                            p: 0.0,
                            pc: 0.0,
                            c_sum: 0.0,
                            n: 0,
                        });
                    }
                    let m = merged.last_mut().expect("pushed");
                    m.p += e.p;
                    if with_cost {
                        m.pc += e.p * e.cost;
                        m.c_sum += e.cost;
                        m.n += 1;
                    }
                }
                for Merged {
                    next,
                    p,
                    pc,
                    c_sum,
                    n,
                } in merged.drain(..)
                {
                    if !(p.is_finite() && p >= 0.0) {
                        return Err(ModelError::Probability {
                            state: s,
                            action: a,
                            next,
                            value: p,
                        });
                    }
                    sum += p;
                    cols.push(next as u32);
                    values.push(p);
                    tsum += pc;
                    let c = match n {
                        0 => 0.0,
                        1 => c_sum,
                        _ if p > 0.0 => pc / p,
                        _ => c_sum / f64::from(n),
                    };
                    let c = self.cost[r] + c;
                    if !c.is_finite() {
                        return Err(ModelError::TransitionCost {
                            state: s,
                            action: a,
                            next,
                            value: c,
                        });
                    }
                    if self.has_transition_cost {
                        entry_cost.push(sign * c);
                    }
                }
                let within = (sum - 1.0).abs() <= self.row_tolerance; // false for NaN
                if !within {
                    return Err(ModelError::RowSum {
                        state: s,
                        action: a,
                        sum,
                    });
                }
                // Rows within tolerance are renormalized so that identities hold exactly.
                for v in &mut values[start..] {
                    *v /= sum;
                }
                let c = self.cost[r] + tsum / sum;
                if !c.is_finite() {
                    return Err(ModelError::Cost {
                        state: s,
                        action: a,
                        value: c,
                    });
                }
                cost[r] = sign * c;
                row_ptr.push(cols.len());
            }
        }
        let pattern = Arc::new(Pattern::new(ns, na, row_ptr, cols));
        let transition_cost = self
            .has_transition_cost
            .then(|| TransitionCost::new(pattern.clone(), entry_cost));
        Ok(Mdp {
            gamma: self.gamma,
            initial,
            kernel: Kernel::new(pattern, values),
            cost,
            transition_cost,
            available: Arc::new(if partial { available } else { Vec::new() }),
            sense: self.sense,
        })
    }
}
