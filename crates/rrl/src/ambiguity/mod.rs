//! Ambiguity sets around a nominal kernel (SPEC §3): projection, membership, and (for
//! polyhedral sets) worst-case oracles.

pub mod kl;
pub mod l2;
pub mod polyhedral;
mod rows;
pub mod simplex;
mod srect;

use std::sync::Arc;

pub use kl::KlBall;
pub use l2::{project_simplices_ball, L2Ball};
pub use polyhedral::{Norm, PolyhedralBall};

use crate::model::{Kernel, Pattern};

/// Which next states nature may use (SPEC §3).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Support {
    /// Any next state.
    #[default]
    Full,
    /// Only the next states listed for `(s, a)` in the model.
    Nominal,
}

/// A radius: one number, one per state (s-rectangular) or one per pair (sa-rectangular).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(untagged)]
pub enum Radius {
    /// The same radius everywhere.
    Scalar(f64),
    /// One radius per state (s-rectangular sets) or per pair `s·A + a` (sa-rectangular).
    PerBlock(Vec<f64>),
}

/// An invalid ambiguity-set setting, naming where it fails.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AmbiguityError {
    #[error("{set}: radius {value} for {place} is negative or not finite")]
    /// `set`: radius `value` for `place` is negative or not finite.
    Radius {
        /// The set's name.
        set: &'static str,
        /// Where (the state or pair).
        place: String,
        /// The value given.
        value: f64,
    },
    #[error("{set}: {expected} radii needed (one per {per}), got {got}")]
    /// `set`: `expected` radii needed (one per `per`), got `got`.
    RadiusCount {
        /// The set's name.
        set: &'static str,
        /// What each radius is for.
        per: &'static str,
        /// How many were expected.
        expected: usize,
        /// How many were given.
        got: usize,
    },
    #[error("{set}: floor {floor} on row (s={state}, a={action}) with {entries} next states leaves no kernel (floor × entries > 1)")]
    /// `set`: floor `floor` on row (s=`state`, a=`action`) with `entries` next states leaves no kernel (floor × entries > 1).
    Floor {
        /// The set's name.
        set: &'static str,
        /// The state.
        state: usize,
        /// The action.
        action: usize,
        /// The floor.
        floor: f64,
        /// The row's number of next states.
        entries: usize,
    },
    #[error("unknown ambiguity set {name:?}: {message}")]
    /// Unknown ambiguity set `name` (the message lists the names [`SetKind`] has).
    UnknownSet {
        /// The name given.
        name: String,
        /// What is wrong, with the names there are.
        message: String,
    },
    #[error("{0}")]
    /// The set would be larger than [`crate::model::limits`] allow.
    Size(String),
    #[error("floor {floor} is negative or not finite")]
    /// Floor `floor` is negative or not finite.
    FloorValue {
        /// The floor.
        floor: f64,
    },
    #[error("{set}: {reason}")]
    /// `set`: `reason`.
    Unsupported {
        /// The set's name.
        set: &'static str,
        /// Why.
        reason: String,
    },
    #[error("{set}: the nominal row (s={state}, a={action}) has an entry {value} below the floor {floor}, so the nominal kernel lies outside its own set")]
    /// `set`: the nominal row (s=`state`, a=`action`) has an entry `value` below the floor `floor`, so the nominal kernel lies outside its own set.
    NominalOutside {
        /// The set's name.
        set: &'static str,
        /// The state.
        state: usize,
        /// The action.
        action: usize,
        /// The value given.
        value: f64,
        /// The floor.
        floor: f64,
    },
}

/// A set `Ξ` of kernels over a fixed pattern (the support rule decides which).
pub trait AmbiguitySet: Send + Sync {
    /// The name used in files and messages.
    fn name(&self) -> &'static str;
    /// The nominal kernel `ξ⁰`, on the set's pattern.
    fn nominal(&self) -> &Kernel;
    /// The pattern (next states of each pair).
    fn pattern(&self) -> &Arc<Pattern> {
        self.nominal().pattern()
    }
    /// Euclidean projection of kernel values (over the pattern) onto the set, in place.
    fn project(&self, xi: &mut [f64]);
    /// [`Self::project`] for the states `states` alone, whose entries `xi` holds (a window of
    /// the kernel): projections of disjoint ranges may run at once and together give
    /// `project`'s result, bit for bit. Returns `false`, writing nothing, for a set that
    /// cannot project part of a kernel (the default).
    fn project_states(&self, states: std::ops::Range<usize>, xi: &mut KernelRows<'_>) -> bool {
        let _ = (states, xi);
        false
    }
    /// Whether `xi` lies in the set up to `tol`.
    fn contains(&self, xi: &[f64], tol: f64) -> bool;
}

/// Whether a set couples the rows of a state (s-rectangular) or not (sa-rectangular).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Rectangularity {
    /// Each row `(s, a)` has its own budget.
    StateAction,
    /// The rows of a state share one budget.
    State,
}

/// A linear objective for the worst-case oracles: `v` over next states, and optionally every
/// state sorted by ascending `v` (exactly: dense rows are then read off it in linear time).
///
/// With `cols`, `v` is read through `cols` instead of the pattern's next states: an objective
/// given per entry (`cols` the identity) puts a value of its own on every transition, as costs
/// on transitions need (`z = c(s,a,s') + γ v(s')`); `order` must then be `None`.
#[derive(Clone, Copy, Debug)]
pub struct Objective<'a> {
    /// The values `v[s']` of next states the objective weighs.
    pub v: &'a [f64],
    /// Entries of each row sorted by `v` of their next state, where known.
    pub order: Option<&'a [u32]>,
    /// Next state of each entry, where known.
    pub cols: Option<&'a [u32]>,
}

impl<'a> Objective<'a> {
    /// An objective with values `v` only (no sorted order or next states known).
    pub fn new(v: &'a [f64]) -> Self {
        Objective {
            v,
            order: None,
            cols: None,
        }
    }
    /// An objective per pattern entry: entry `k` has value `z[k]`; `identity[k] = k`.
    pub fn per_entry(z: &'a [f64], identity: &'a [u32]) -> Self {
        Objective {
            v: z,
            order: None,
            cols: Some(identity),
        }
    }
    /// Where entry `k` reads its value: `v[cols[k]]`.
    #[inline]
    pub fn cols<'b>(&'b self, p: &'b Pattern) -> &'b [u32] {
        self.cols.unwrap_or(p.cols())
    }
}

/// Reusable buffers for the oracles (one per thread).
#[derive(Default, Debug)]
pub struct OracleScratch {
    idx: Vec<usize>,
    pairs: Vec<(f64, usize)>,
    segs: Vec<(f64, f64)>,
    seg_ptr: Vec<usize>,
    eps: Vec<f64>,
    row: Vec<f64>,
    y: Vec<f64>,
    f: Vec<f64>,
    g: Vec<f64>,
    h: Vec<f64>,
    bp: Vec<f64>,
    l1: Vec<rows::L1RowProx>,
}

/// Some of a kernel's entries, `base..base + len`, indexed by their numbers in the whole
/// kernel: what the oracles write a state's rows into. A parallel sweep gives each task the
/// window of its own states (no kernel-length buffer per thread).
#[derive(Debug)]
pub struct KernelRows<'a> {
    base: usize,
    data: &'a mut [f64],
}

impl<'a> KernelRows<'a> {
    /// The whole kernel.
    pub fn whole(data: &'a mut [f64]) -> Self {
        KernelRows { base: 0, data }
    }

    /// The entries `base..base + data.len()`.
    pub fn window(base: usize, data: &'a mut [f64]) -> Self {
        KernelRows { base, data }
    }

    /// The number of the first entry.
    pub fn base(&self) -> usize {
        self.base
    }

    /// The entries, from the first.
    pub fn values(&mut self) -> &mut [f64] {
        self.data
    }

    /// The entries before entry `k` and those from `k` on.
    pub fn split_at(self, k: usize) -> (KernelRows<'a>, KernelRows<'a>) {
        let (head, tail) = self.data.split_at_mut(k - self.base);
        (
            KernelRows::window(self.base, head),
            KernelRows::window(k, tail),
        )
    }
}

impl std::ops::Index<usize> for KernelRows<'_> {
    type Output = f64;
    #[inline(always)]
    fn index(&self, k: usize) -> &f64 {
        &self.data[k - self.base]
    }
}

impl std::ops::IndexMut<usize> for KernelRows<'_> {
    #[inline(always)]
    fn index_mut(&mut self, k: usize) -> &mut f64 {
        &mut self.data[k - self.base]
    }
}

impl std::ops::Index<std::ops::Range<usize>> for KernelRows<'_> {
    type Output = [f64];
    #[inline(always)]
    fn index(&self, r: std::ops::Range<usize>) -> &[f64] {
        &self.data[r.start - self.base..r.end - self.base]
    }
}

impl std::ops::IndexMut<std::ops::Range<usize>> for KernelRows<'_> {
    #[inline(always)]
    fn index_mut(&mut self, r: std::ops::Range<usize>) -> &mut [f64] {
        &mut self.data[r.start - self.base..r.end - self.base]
    }
}

/// A rectangular set of direct kernels with worst-case oracles for linear objectives
/// (SPEC §3). Internally nature maximizes a cost.
pub trait RectangularSet: AmbiguitySet {
    /// Whether the set is (s, a)- or s-rectangular.
    fn rectangularity(&self) -> Rectangularity;

    /// Whether the set holds the nominal kernel alone, so that every oracle answers with it
    /// whatever the values (default: no).
    fn is_nominal_only(&self) -> bool {
        false
    }

    /// `max ⟨ξ(s,a,·), v⟩` over the kernels of the set whose other rows are nominal (for an
    /// s-rectangular set: the whole budget of state `s` on row `a`). Writes row `(s, a)` of
    /// `xi` (full-length kernel values) and returns the maximum.
    fn row_worst(
        &self,
        s: usize,
        a: usize,
        obj: Objective<'_>,
        xi: &mut KernelRows<'_>,
        sc: &mut OracleScratch,
    ) -> f64;

    /// `max Σ_a w_a ⟨ξ(s,a,·), v⟩` over the state's kernels, for agent weights `w ≥ 0`. Writes
    /// the rows of state `s` into `xi` and returns the maximum. The default is the
    /// sa-rectangular one (each row on its own); s-rectangular sets override it.
    fn worst_case(
        &self,
        s: usize,
        w: &[f64],
        obj: Objective<'_>,
        xi: &mut KernelRows<'_>,
        sc: &mut OracleScratch,
    ) -> f64 {
        sa_worst_case(self, s, w, obj, xi, sc)
    }

    /// The robust choice at state `s`: `min_{π∈Δ(A)} max_ξ Σ_a π_a (cost_a + γ ⟨ξ(s,a,·), v⟩)`.
    /// Writes `π` (one weight per action) and a worst kernel for it into `xi`; returns the
    /// value. `(π, ξ)` is a saddle point: no action does better than the value against `ξ`.
    /// Deterministic for sa-rectangular sets (the default), randomized in general for
    /// s-rectangular ones (which override it).
    #[allow(clippy::too_many_arguments)]
    fn robust_choice(
        &self,
        s: usize,
        cost: &[f64],
        gamma: f64,
        obj: Objective<'_>,
        pi: &mut [f64],
        xi: &mut KernelRows<'_>,
        sc: &mut OracleScratch,
    ) -> f64 {
        sa_robust_choice(self, s, cost, gamma, obj, pi, xi, sc)
    }
}

/// The sa-rectangular worst case: each row with positive weight on its own; the others
/// nominal.
pub(crate) fn sa_worst_case<S: RectangularSet + ?Sized>(
    set: &S,
    s: usize,
    w: &[f64],
    obj: Objective<'_>,
    xi: &mut KernelRows<'_>,
    sc: &mut OracleScratch,
) -> f64 {
    let p = set.nominal().pattern().clone();
    let x0 = set.nominal().values();
    let mut value = 0.0;
    for a in 0..p.n_actions() {
        if w[a] > 0.0 {
            value += w[a] * set.row_worst(s, a, obj, xi, sc);
        } else {
            let r = p.row(s, a);
            xi[r.clone()].copy_from_slice(&x0[r]);
        }
    }
    value
}

/// The sa-rectangular robust choice: the best action against its own worst row (ties to the
/// lowest index), deterministic.
#[allow(clippy::too_many_arguments)]
pub(crate) fn sa_robust_choice<S: RectangularSet + ?Sized>(
    set: &S,
    s: usize,
    cost: &[f64],
    gamma: f64,
    obj: Objective<'_>,
    pi: &mut [f64],
    xi: &mut KernelRows<'_>,
    sc: &mut OracleScratch,
) -> f64 {
    let p = set.nominal().pattern().clone();
    let na = p.n_actions();
    let mut best = (f64::INFINITY, 0usize);
    for a in 0..na {
        let q = cost[a] + gamma * set.row_worst(s, a, obj, xi, sc);
        if q < best.0 {
            best = (q, a);
        }
    }
    pi[..na].fill(0.0);
    pi[best.1] = 1.0;
    // Every row stays at its worst: a saddle point, not only a response to the chosen action.
    best.0
}

/// The names of SPEC §3, and which builder each one takes.
pub const SET_NAMES: [&str; 8] = [
    "sa-rect-l1",
    "sa-rect-l2",
    "sa-rect-linf",
    "sa-rect-kl",
    "s-rect-l1",
    "s-rect-l2",
    "s-rect-linf",
    "none",
];

/// Builds a set of SPEC §3 by name.
pub fn build(
    name: &str,
    nominal: &Kernel,
    radius: &Radius,
    support: Support,
    floor: f64,
) -> Result<Box<dyn RectangularSet>, AmbiguityError> {
    let kind: SetKind = serde_json::from_value(serde_json::Value::String(name.to_string()))
        .map_err(|e| AmbiguityError::UnknownSet {
            name: name.to_string(),
            message: e.to_string(),
        })?;
    build_kind(kind, nominal, radius, support, floor)
}

/// [`build`] for a set named by its [`SetKind`].
pub fn build_kind(
    kind: SetKind,
    nominal: &Kernel,
    radius: &Radius,
    support: Support,
    floor: f64,
) -> Result<Box<dyn RectangularSet>, AmbiguityError> {
    if !(floor.is_finite() && floor >= 0.0) {
        return Err(AmbiguityError::FloorValue { floor });
    }
    Ok(match kind {
        SetKind::SaRectL1 => Box::new(PolyhedralBall::sa_rect_l1(nominal, radius, support, floor)?),
        SetKind::SRectL1 => Box::new(PolyhedralBall::s_rect_l1(nominal, radius, support, floor)?),
        SetKind::SaRectLinf => Box::new(PolyhedralBall::sa_rect_linf(
            nominal, radius, support, floor,
        )?),
        SetKind::SRectLinf => Box::new(PolyhedralBall::s_rect_linf(
            nominal, radius, support, floor,
        )?),
        SetKind::SaRectL2 => Box::new(L2Ball::sa_rect(nominal, radius, support, floor)?),
        SetKind::SRectL2 => Box::new(L2Ball::s_rect(nominal, radius, support, floor)?),
        SetKind::SaRectKl => Box::new(KlBall::sa_rect(nominal, radius, support, floor)?),
        // One kernel, the nominal one: entries of probability 0 outside its pattern change
        // nothing, so `support` does not widen it (a full pattern would be S×A×S).
        SetKind::None => Box::new(NoAmbiguity::new(nominal.clone())),
    })
}

/// The ambiguity set families (SPEC §3).
#[derive(
    Clone, Copy, Debug, Default, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize,
)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "kebab-case")]
pub enum SetKind {
    /// The nominal kernel only.
    #[default]
    None,
    /// An L1 ball around each row `(s, a)`.
    SaRectL1,
    /// One L1 budget per state, shared by its actions.
    SRectL1,
    /// An L∞ box around each row.
    SaRectLinf,
    /// One L∞ budget per state.
    SRectLinf,
    /// An L2 ball around each row.
    SaRectL2,
    /// One L2 budget per state.
    SRectL2,
    /// A KL ball around each row.
    SaRectKl,
}

impl SetKind {
    /// The name problem files use (`"s-rect-l1"`, ...).
    pub fn name(self) -> String {
        serde_json::to_value(self)
            .ok()
            .and_then(|v| v.as_str().map(str::to_string))
            .unwrap_or_default()
    }
}

/// The nominal kernel on the pattern the support rule allows; `full` support on a model whose
/// dense pattern (`S·A·S` entries) exceeds [`crate::model::limits`] is an error.
pub fn nominal_on_support(nominal: &Kernel, support: Support) -> Result<Kernel, AmbiguityError> {
    match support {
        Support::Nominal => Ok(nominal.clone()),
        Support::Full => {
            let p = nominal.pattern();
            full_support_entries(p)?;
            Ok(nominal.on_pattern(Arc::new(Pattern::dense(p.n_states(), p.n_actions()))))
        }
    }
}

/// The entries (`S·A·S`) of the pattern `support = "full"` gives a model of pattern `nominal`,
/// or the error of [`crate::model::limits`] when that is too large to build.
pub fn full_support_entries(nominal: &Pattern) -> Result<u64, AmbiguityError> {
    let (ns, na) = (nominal.n_states() as u64, nominal.n_actions() as u64);
    let entries = ns.saturating_mul(ns).saturating_mul(na);
    crate::model::limits::check(ns, na, entries).map_err(|e| {
        AmbiguityError::Size(format!(
            "support = \"full\" lists every next state of every pair: {e}; use support = \"nominal\""
        ))
    })?;
    Ok(entries)
}

/// `ξ = ξ⁰`: no ambiguity.
#[derive(Clone, Debug)]
pub struct NoAmbiguity {
    nominal: Kernel,
}

impl NoAmbiguity {
    /// The set holding only `nominal`.
    pub fn new(nominal: Kernel) -> Self {
        NoAmbiguity { nominal }
    }
}

impl RectangularSet for NoAmbiguity {
    fn rectangularity(&self) -> Rectangularity {
        Rectangularity::StateAction
    }
    fn is_nominal_only(&self) -> bool {
        true
    }
    fn row_worst(
        &self,
        s: usize,
        a: usize,
        obj: Objective<'_>,
        xi: &mut KernelRows<'_>,
        _sc: &mut OracleScratch,
    ) -> f64 {
        let p = self.nominal.pattern();
        let r = p.row(s, a);
        xi[r.clone()].copy_from_slice(&self.nominal.values()[r.clone()]);
        let cols = obj.cols(p);
        r.map(|k| self.nominal.values()[k] * obj.v[cols[k] as usize])
            .sum()
    }
}

impl AmbiguitySet for NoAmbiguity {
    fn name(&self) -> &'static str {
        "none"
    }
    fn nominal(&self) -> &Kernel {
        &self.nominal
    }
    fn project(&self, xi: &mut [f64]) {
        xi.copy_from_slice(self.nominal.values());
    }
    fn project_states(&self, _states: std::ops::Range<usize>, xi: &mut KernelRows<'_>) -> bool {
        let base = xi.base();
        let xi = xi.values();
        xi.copy_from_slice(&self.nominal.values()[base..base + xi.len()]);
        true
    }
    fn contains(&self, xi: &[f64], tol: f64) -> bool {
        xi.iter()
            .zip(self.nominal.values())
            .all(|(a, b)| (a - b).abs() <= tol)
    }
}

/// What is wrong with kernel values `xi` as a member of `set`, within `tol`: a row off the
/// simplex (naming it), or outside the set's radius or floor; `None` when it is a member.
/// Solvers run this on every kernel they report, so a defect becomes a failed status rather
/// than a wrong answer.
pub fn kernel_trouble(set: &dyn AmbiguitySet, xi: &[f64], tol: f64) -> Option<String> {
    let p = set.pattern();
    if xi.len() != p.nnz() {
        return Some(format!(
            "the kernel has {} entries, the set's pattern {}",
            xi.len(),
            p.nnz()
        ));
    }
    for s in 0..p.n_states() {
        for a in 0..p.n_actions() {
            let row = &xi[p.row(s, a)];
            let sum: f64 = row.iter().sum();
            let within = (sum - 1.0).abs() <= tol; // false for NaN
            if !within {
                return Some(format!(
                    "{}: kernel row (s={s}, a={a}) sums to {sum}, not 1",
                    set.name()
                ));
            }
            if let Some(v) = row.iter().find(|&&v| v < -tol || v.is_nan()) {
                return Some(format!(
                    "{}: kernel row (s={s}, a={a}) has the entry {v}",
                    set.name()
                ));
            }
        }
    }
    if !set.contains(xi, tol) {
        return Some(format!(
            "{}: the kernel lies outside the set (its radius or floor) by more than {tol:e}",
            set.name()
        ));
    }
    None
}

/// Checks a floor against every row of the pattern and the nominal kernel.
pub(crate) fn check_floor(
    set: &'static str,
    nominal: &Kernel,
    floor: f64,
) -> Result<(), AmbiguityError> {
    let p = nominal.pattern();
    for s in 0..p.n_states() {
        for a in 0..p.n_actions() {
            let r = p.row(s, a);
            if floor * r.len() as f64 > 1.0 + 1e-12 {
                return Err(AmbiguityError::Floor {
                    set,
                    state: s,
                    action: a,
                    floor,
                    entries: r.len(),
                });
            }
            if let Some(&value) = nominal.values()[r].iter().find(|&&v| v < floor - 1e-12) {
                return Err(AmbiguityError::NominalOutside {
                    set,
                    state: s,
                    action: a,
                    value,
                    floor,
                });
            }
        }
    }
    Ok(())
}

/// Resolves a radius into one value per block (state or pair), validating it.
pub(crate) fn resolve_radius(
    set: &'static str,
    radius: &Radius,
    blocks: usize,
    per: &'static str,
    n_actions: usize,
) -> Result<Vec<f64>, AmbiguityError> {
    let r = match radius {
        Radius::Scalar(v) => vec![*v; blocks],
        Radius::PerBlock(v) if v.len() == blocks => v.clone(),
        Radius::PerBlock(v) => {
            return Err(AmbiguityError::RadiusCount {
                set,
                per,
                expected: blocks,
                got: v.len(),
            })
        }
    };
    for (i, &value) in r.iter().enumerate() {
        if !(value.is_finite() && value >= 0.0) {
            let place = if per == "state" {
                format!("state {i}")
            } else {
                format!("(s={}, a={})", i / n_actions, i % n_actions)
            };
            return Err(AmbiguityError::Radius { set, place, value });
        }
    }
    Ok(r)
}

impl AmbiguitySet for MixtureSimplexSet {
    fn name(&self) -> &'static str {
        "mixture-simplex"
    }
    fn nominal(&self) -> &Kernel {
        &self.nominal
    }
    fn project(&self, xi: &mut [f64]) {
        simplex::project(xi);
    }
    fn contains(&self, xi: &[f64], tol: f64) -> bool {
        xi.iter().all(|&x| x >= -tol) && (xi.iter().sum::<f64>() - 1.0).abs() <= tol
    }
}

/// The weights simplex of a mixture kernel, seen as a set (its `nominal` is the kernel of the
/// starting weights).
#[derive(Clone, Debug)]
pub struct MixtureSimplexSet {
    /// The nominal kernel (the only member).
    pub nominal: Kernel,
}
