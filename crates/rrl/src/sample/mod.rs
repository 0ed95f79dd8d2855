//! Trajectory sampling and the estimators of SPEC §6.
//!
//! Every trajectory draws from its own ChaCha8 stream keyed by `(seed, call, trajectory)`, and
//! batches are summed in a fixed order, so results are bit-identical for any thread count.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::eval::{EvalError, Problem, ProblemWorkspace};
use crate::kernel::KernelParameterization;
use crate::model::Pattern;
use crate::policy::PolicyParameterization;
use crate::utility::{Shape, Utility, UtilityError};

/// How trajectories end (SPEC §6).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum HorizonMode {
    /// Fixed horizon `H` with weights `γ^h` (bias `O(γ^H)`).
    #[default]
    Truncated,
    /// Random horizon `P(H ≥ h) = γ^h` with weights 1: unbiased for the untruncated values.
    Random,
}

/// Default floor on sampled occupancies before `∇f`, as a fraction of the total mass (SPEC §4).
pub const DEFAULT_FLOOR: f64 = 1e-8;

/// Vose alias tables for many small distributions stored back to back.
#[derive(Clone, Debug, Default)]
pub struct AliasTables {
    threshold: Vec<f64>,
    alias: Vec<u32>,
}

impl AliasTables {
    /// Builds one table per range `ranges[i]` of `weights`.
    pub fn build(weights: &[f64], ranges: impl Iterator<Item = std::ops::Range<usize>>) -> Self {
        let mut t = AliasTables {
            threshold: vec![0.0; weights.len()],
            alias: vec![0; weights.len()],
        };
        let (mut small, mut large, mut p) = (Vec::new(), Vec::new(), Vec::new());
        for r in ranges {
            fill_table(
                &weights[r.clone()],
                &mut t.threshold[r.clone()],
                &mut t.alias[r],
                &mut small,
                &mut large,
                &mut p,
            );
        }
        t
    }

    /// One table per row `ptr[r]..ptr[r + 1]` of `weights`; large kernels are built in
    /// parallel (each row's table is the same whatever the thread count).
    pub fn build_rows(weights: &[f64], ptr: &[usize]) -> Self {
        let rows = ptr.len().saturating_sub(1);
        if weights.len() < PARALLEL_ALIAS_ENTRIES || rows < 2 {
            let mut t = AliasTables {
                threshold: vec![0.0; weights.len()],
                alias: vec![0; weights.len()],
            };
            if rows > 0 {
                fill_rows(weights, ptr, 0..rows, &mut t.threshold, &mut t.alias);
            }
            return t;
        }
        let mut t = AliasTables {
            threshold: vec![0.0; weights.len()],
            alias: vec![0; weights.len()],
        };
        // Chunks of whole rows with their slices of the tables.
        let th = crate::model::row_pieces(&mut t.threshold, ptr, rows, ALIAS_CHUNK_ROWS);
        let al = crate::model::row_pieces(&mut t.alias, ptr, rows, ALIAS_CHUNK_ROWS);
        th.into_par_iter()
            .zip(al)
            .for_each(|((r0, r1, th), (_, _, al))| fill_rows(weights, ptr, r0..r1, th, al));
        t
    }

    /// Draws an index in `0..len` of the table starting at `base`, from one 64-bit word.
    #[inline(always)]
    pub fn draw(&self, base: usize, len: usize, u: u64) -> usize {
        // Rows have fewer than 2^32 entries (a pattern's indices are `u32`), so the product
        // stays below 2^64 and `base + i` is an entry: neither can overflow.
        let i = ((u >> 32).wrapping_mul(len as u64) >> 32) as usize;
        let frac = (u as u32) as f64 * (1.0 / 4_294_967_296.0);
        // `if frac < threshold { i } else { alias }` without a branch: the comparison is a coin
        // flip, and a mispredicted branch stalls every trajectory walked beside this one.
        let at = base.wrapping_add(i);
        let (t, alias) = (self.threshold[at], self.alias[at] as usize);
        let keep = ((frac < t) as usize).wrapping_neg();
        alias ^ ((i ^ alias) & keep)
    }
}

/// The tables of rows `rows` (entries `ptr[r]..ptr[r + 1]` of `weights`) into `threshold` and
/// `alias`, which start at the first row's first entry.
fn fill_rows(
    weights: &[f64],
    ptr: &[usize],
    rows: std::ops::Range<usize>,
    threshold: &mut [f64],
    alias: &mut [u32],
) {
    let base = ptr[rows.start];
    let (mut small, mut large, mut p) = (Vec::new(), Vec::new(), Vec::new());
    let mut r = rows.start;
    // Four short rows at a time, side by side (the same tables as one at a time).
    while r + ROW_LANES <= rows.end && ptr[r + ROW_LANES] - ptr[r] <= ROW_LANES * SMALL_TABLE {
        let lens: [usize; ROW_LANES] = std::array::from_fn(|i| ptr[r + i + 1] - ptr[r + i]);
        if lens.iter().any(|&n| n > SMALL_TABLE) {
            break;
        }
        let (lo, hi) = (ptr[r] - base, ptr[r + ROW_LANES] - base);
        vose_rows(
            &weights[ptr[r]..ptr[r + ROW_LANES]],
            lens,
            &mut threshold[lo..hi],
            &mut alias[lo..hi],
        );
        r += ROW_LANES;
    }
    for r in r..rows.end {
        let (lo, hi) = (ptr[r], ptr[r + 1]);
        fill_table(
            &weights[lo..hi],
            &mut threshold[lo - base..hi - base],
            &mut alias[lo - base..hi - base],
            &mut small,
            &mut large,
            &mut p,
        );
    }
}

/// Vose's construction for one distribution `w` into its table slices; rows of at most
/// [`SMALL_TABLE`] entries keep their stacks and scaled weights on the stack.
fn fill_table(
    w: &[f64],
    threshold: &mut [f64],
    alias: &mut [u32],
    small: &mut Vec<usize>,
    large: &mut Vec<usize>,
    p: &mut Vec<f64>,
) {
    let n = w.len();
    if n <= SMALL_TABLE {
        vose_small(w, threshold, alias);
    } else {
        p.resize(n, 0.0);
        vose(w, threshold, alias, small, large, &mut p[..n]);
    }
}

/// Rows up to this long build their tables with [`vose_small`].
const SMALL_TABLE: usize = 64;

/// Rows built side by side in [`vose_rows`] by [`fill_rows`].
const ROW_LANES: usize = 4;

/// Vose's construction ([`vose`]) for `N` consecutive rows of `lens[i]` (at most
/// [`SMALL_TABLE`]) entries each, stored back to back in `w` and in the table slices: the
/// stacks on the stack and without data-dependent branches (whether an entry is small is a
/// coin flip to the branch predictor), the rows' pops and pushes taken in lockstep so that one
/// row's chain of dependent steps overlaps the others'. Each row's stacks, pops and pushes are
/// [`vose`]'s, so its table is the same.
fn vose_rows<const N: usize>(
    w: &[f64],
    lens: [usize; N],
    threshold: &mut [f64],
    alias: &mut [u32],
) {
    let mut start = [0usize; N];
    for i in 1..N {
        start[i] = start[i - 1] + lens[i - 1];
    }
    let mut p = [[0.0f64; SMALL_TABLE]; N];
    // Each stack's top is at its length − 1; a slot past the top may hold anything.
    let mut small = [[0u8; SMALL_TABLE + 1]; N];
    let mut large = [[0u8; SMALL_TABLE + 1]; N];
    let (mut ns, mut nl) = ([0usize; N], [0usize; N]);
    for i in 0..N {
        let (n, wi) = (lens[i], &w[start[i]..start[i] + lens[i]]);
        debug_assert!(n <= SMALL_TABLE);
        let total: f64 = wi.iter().sum();
        for (pj, x) in p[i].iter_mut().zip(wi) {
            *pj = x / total * n as f64;
        }
        for (j, &v) in p[i][..n].iter().enumerate() {
            small[i][ns[i]] = j as u8;
            large[i][nl[i]] = j as u8;
            let is_small = (v < 1.0) as usize;
            ns[i] += is_small;
            nl[i] += 1 - is_small;
        }
    }
    loop {
        let mut busy = false;
        for i in 0..N {
            if ns[i] == 0 || nl[i] == 0 {
                continue;
            }
            busy = true;
            let sj = small[i][ns[i] - 1] as usize;
            let l = large[i][nl[i] - 1] as usize;
            ns[i] -= 1;
            threshold[start[i] + sj] = p[i][sj];
            alias[start[i] + sj] = l as u32;
            p[i][l] -= 1.0 - p[i][sj];
            // `l` moves from the large stack to the small one when it has dropped below 1.
            let moved = (p[i][l] < 1.0) as usize;
            small[i][ns[i]] = l as u8;
            ns[i] += moved;
            nl[i] -= moved;
        }
        if !busy {
            break;
        }
    }
    for i in 0..N {
        for &j in large[i][..nl[i]].iter().chain(&small[i][..ns[i]]) {
            threshold[start[i] + j as usize] = 1.0;
            alias[start[i] + j as usize] = j as u32;
        }
    }
}

/// [`vose_rows`] for one row of at most [`SMALL_TABLE`] entries.
fn vose_small(w: &[f64], threshold: &mut [f64], alias: &mut [u32]) {
    vose_rows(w, [w.len()], threshold, alias);
}

/// Vose's construction with the stacks `small`, `large` and the scratch `p` (`w.len()` long).
fn vose(
    w: &[f64],
    threshold: &mut [f64],
    alias: &mut [u32],
    small: &mut Vec<usize>,
    large: &mut Vec<usize>,
    p: &mut [f64],
) {
    let n = w.len();
    let total: f64 = w.iter().sum();
    for (pi, x) in p.iter_mut().zip(w) {
        *pi = x / total * n as f64;
    }
    small.clear();
    large.clear();
    for (i, &v) in p.iter().enumerate() {
        if v < 1.0 {
            small.push(i);
        } else {
            large.push(i);
        }
    }
    while let (Some(&s), Some(&l)) = (small.last(), large.last()) {
        small.pop();
        threshold[s] = p[s];
        alias[s] = l as u32;
        p[l] -= 1.0 - p[s];
        if p[l] < 1.0 {
            large.pop();
            small.push(l);
        }
    }
    for &i in large.iter().chain(small.iter()) {
        threshold[i] = 1.0;
        alias[i] = i as u32;
    }
}

/// Kernels with fewer entries build their alias tables on one thread even with a
/// [`crate::duo::Duo`] (the hand-off would cost about what the half saves).
const SPLIT_ALIAS_ENTRIES: usize = 1000;

/// Kernels with at least this many entries get their alias tables built in parallel, in
/// chunks of `ALIAS_CHUNK_ROWS` rows.
const PARALLEL_ALIAS_ENTRIES: usize = 20_000;
const ALIAS_CHUNK_ROWS: usize = 256;

/// One step of a trajectory: state, action and the pattern entry `k` of the transition taken.
#[derive(Clone, Copy, Debug, Default)]
pub struct Step {
    /// The state.
    pub state: u32,
    /// The action.
    pub action: u32,
    /// The pattern entry of the transition taken (it names the next state).
    pub entry: u32,
}

/// Alias tables for the rows `ptr[r]..ptr[r + 1]` of weights that change from time to time,
/// each row's table built the first time a draw needs it (a row's table is the same whether
/// it is built then or with all the others, so draws do not depend on which rows were built).
#[derive(Clone, Debug)]
struct LazyTables<'a> {
    ptr: std::borrow::Cow<'a, [usize]>,
    weights: Vec<f64>,
    tables: AliasTables,
    /// Row `r`'s table is current when `stamp[r] == generation`.
    stamp: Vec<u32>,
    generation: u32,
    scratch: (Vec<usize>, Vec<usize>, Vec<f64>),
}

impl<'a> LazyTables<'a> {
    fn new(ptr: std::borrow::Cow<'a, [usize]>, weights: &[f64]) -> Self {
        let rows = ptr.len().saturating_sub(1);
        let n = weights.len();
        LazyTables {
            ptr,
            weights: weights.to_vec(),
            tables: AliasTables {
                threshold: vec![0.0; n],
                alias: vec![0; n],
            },
            stamp: vec![0; rows],
            generation: 1,
            scratch: Default::default(),
        }
    }

    /// New weights (same rows); every table is stale.
    fn set(&mut self, weights: &[f64]) {
        assert_eq!(
            weights.len(),
            self.weights.len(),
            "weights must keep their rows"
        );
        self.weights.copy_from_slice(weights);
        self.generation = self.generation.wrapping_add(1);
        if self.generation == 0 {
            self.stamp.iter_mut().for_each(|t| *t = 0);
            self.generation = 1;
        }
    }

    /// Draws from row `r` (entries `lo..hi`), building its table first if it is stale.
    #[inline(always)]
    fn draw(&mut self, r: usize, lo: usize, hi: usize, u: u64) -> usize {
        if self.stamp[r] != self.generation {
            self.build_row(r, lo, hi);
        }
        self.tables.draw(lo, hi.wrapping_sub(lo), u)
    }

    /// Builds row `r`'s table (entries `lo..hi`). Out of line, so that the draw around it
    /// stays small enough to inline into the trajectory walk's loop.
    #[cold]
    #[inline(never)]
    fn build_row(&mut self, r: usize, lo: usize, hi: usize) {
        let (small, large, p) = &mut self.scratch;
        fill_table(
            &self.weights[lo..hi],
            &mut self.tables.threshold[lo..hi],
            &mut self.tables.alias[lo..hi],
            small,
            large,
            p,
        );
        self.stamp[r] = self.generation;
    }

    /// Builds every stale table (in parallel for large tables), so that draws need no `&mut`.
    fn build_all(&mut self) {
        if self.stamp.iter().all(|&t| t == self.generation) {
            return;
        }
        let rows = self.stamp.len();
        if self.weights.len() < PARALLEL_ALIAS_ENTRIES {
            // In place: the same tables without a fresh allocation each time.
            if rows > 0 {
                let t = &mut self.tables;
                fill_rows(
                    &self.weights,
                    &self.ptr,
                    0..rows,
                    &mut t.threshold,
                    &mut t.alias,
                );
            }
        } else {
            self.tables = AliasTables::build_rows(&self.weights, &self.ptr);
        }
        self.stamp.iter_mut().for_each(|t| *t = self.generation);
    }

    /// [`Self::build_all`] with the rows in two halves, the second on `duo`'s helper (the
    /// same tables: each row's is its own).
    fn build_all_split(&mut self, duo: &mut crate::duo::Duo) {
        if self.stamp.iter().all(|&t| t == self.generation) {
            return;
        }
        if self.weights.len() < SPLIT_ALIAS_ENTRIES {
            return self.build_all();
        }
        let rows = self.stamp.len();
        let mid = rows / 2;
        let ptr = &self.ptr;
        let split = ptr[mid];
        let (t1, t2) = self.tables.threshold.split_at_mut(split);
        let (a1, a2) = self.tables.alias.split_at_mut(split);
        let weights = &self.weights;
        duo.join(
            || fill_rows(weights, ptr, 0..mid, t1, a1),
            || fill_rows(weights, ptr, mid..rows, t2, a2),
        );
        self.stamp.iter_mut().for_each(|t| *t = self.generation);
    }

    /// Draws from row `r` (entries `lo..hi`) once [`Self::build_all`] has run.
    #[inline(always)]
    fn draw_built(&self, r: usize, lo: usize, hi: usize, u: u64) -> usize {
        debug_assert_eq!(self.stamp[r], self.generation);
        self.tables.draw(lo, hi.wrapping_sub(lo), u)
    }
}

/// Samples trajectories of a policy and a kernel. Both can be replaced between batches
/// ([`Self::set_policy`], [`Self::set_kernel`]) without reallocating; alias tables are built
/// row by row as trajectories reach them, so a batch that visits a small part of a large
/// model costs what it visits.
pub struct Sampler<'a> {
    pattern: &'a Pattern,
    initial: AliasTables,
    policy: LazyTables<'a>,
    kernel: LazyTables<'a>,
    /// Costs on transitions over the pattern (each sampled step pays its own), if any.
    entry_cost: Option<std::sync::Arc<[f64]>>,
    /// Trajectories drawn ahead for coming estimator calls ([`Self::predraw`]).
    drawn: Vec<Drawn>,
    /// Buffers for the estimators' accumulators, kept between calls ([`Self::recycle`]).
    buffers: Vec<Vec<f64>>,
    /// This thread's trajectory buffers and step weights in [`two_sided_gradient`].
    steps: Vec<Vec<Step>>,
    step_weights: StepWeights,
    /// The helper's tables and buffers in [`two_sided_gradient`], once it has run.
    helper: Option<Box<HelperSide<'a>>>,
}

/// How many accumulator buffers a sampler keeps between estimator calls.
const KEPT_BUFFERS: usize = 64;

/// A zeroed buffer of length `len` from `pool` (one with room for it), or a new one.
fn zeroed_from(pool: &mut Vec<Vec<f64>>, len: usize) -> Vec<f64> {
    let mut v = match pool.iter().rposition(|b| b.capacity() >= len) {
        Some(i) => pool.swap_remove(i),
        None => Vec::new(),
    };
    v.clear();
    v.resize(len, 0.0);
    v
}

impl<'a> Sampler<'a> {
    /// A sampler of `pattern` with kernel values `kernel`, policy `pi[s·A + a]` and initial distribution `initial`.
    pub fn new(pattern: &'a Pattern, kernel: &[f64], pi: &[f64], initial: &[f64]) -> Self {
        let na = pattern.n_actions();
        let ns = pattern.n_states();
        let policy_rows: Vec<usize> = (0..=ns).map(|s| s * na).collect();
        Sampler {
            pattern,
            initial: AliasTables::build(initial, std::iter::once(0..ns)),
            policy: LazyTables::new(policy_rows.into(), pi),
            kernel: LazyTables::new(pattern.row_ptr().into(), kernel),
            entry_cost: None,
            drawn: Vec::new(),
            buffers: Vec::new(),
            steps: Vec::new(),
            step_weights: StepWeights::default(),
            helper: None,
        }
    }

    /// Takes back an estimate it returned (or any buffer) once the caller is done with it:
    /// the next estimates reuse it instead of allocating, which for a large kernel saves
    /// mapping fresh pages in every call. Results do not depend on it.
    pub fn recycle(&mut self, buffer: Vec<f64>) {
        if self.buffers.len() < KEPT_BUFFERS {
            self.buffers.push(buffer);
        }
    }

    /// Makes every sampled step pay the cost `costs[k]` of the transition `k` it takes, besides
    /// `r̂(s, a)` (SPEC §1, §6): costs over the sampler's pattern, internal sense.
    pub fn with_transition_cost(mut self, costs: &[f64]) -> Self {
        assert_eq!(
            costs.len(),
            self.pattern.nnz(),
            "costs must match the pattern"
        );
        self.entry_cost = Some(costs.into());
        self
    }

    /// Replaces the policy `π(a|s)` (same shape).
    pub fn set_policy(&mut self, pi: &[f64]) {
        self.policy.set(pi);
        if let Some((policy, _)) = self.helper.as_mut().and_then(|h| h.tables.as_mut()) {
            policy.set(pi);
        }
        self.drawn.clear();
    }

    /// Replaces the kernel's values (same pattern).
    pub fn set_kernel(&mut self, kernel: &[f64]) {
        self.kernel.set(kernel);
        if let Some((_, k)) = self.helper.as_mut().and_then(|h| h.tables.as_mut()) {
            k.set(kernel);
        }
        self.drawn.clear();
    }

    /// Draws the trajectories of the estimator calls `calls` (each `(call, batch)`) ahead,
    /// the first on this thread and the second on `duo`'s helper, after building every alias
    /// table (the kernel's in two halves, one on each thread). The next estimate of each of
    /// those calls visits them instead of drawing: the same trajectories, so the same
    /// estimates, bit for bit. Meant for batches too small for the rayon pool.
    pub(crate) fn predraw(
        &mut self,
        duo: &mut crate::duo::Duo,
        seed: u64,
        s: &EstimatorSettings,
        calls: [(u64, Batch); 2],
    ) {
        self.kernel.build_all_split(duo);
        self.policy.build_all();
        let shared = &*self;
        let draw = |(call, b): (u64, Batch)| {
            let mut trajectories: Vec<Vec<Step>> =
                (0..b.trajectories).map(|_| Vec::new()).collect();
            draw_range(
                seed,
                call,
                b,
                s,
                0,
                &mut trajectories,
                &mut |rngs, lens, outs| shared.trajectories_built(rngs, lens, outs),
            );
            Drawn {
                call,
                batch: b,
                trajectories,
            }
        };
        let (a, b) = duo.join(|| draw(calls[0]), || draw(calls[1]));
        self.drawn = vec![a, b];
    }

    /// The trajectories drawn ahead for estimator call `call` with batch `b`, if any.
    fn take_drawn(&mut self, call: u64, b: Batch) -> Option<Drawn> {
        let i = self
            .drawn
            .iter()
            .position(|d| d.call == call && d.batch == b)?;
        Some(self.drawn.swap_remove(i))
    }

    /// Writes `len` steps `s_0, a_0, s_0→s_1, ...` into `out` (the last step's transition is
    /// drawn too, so `entry` always names the next state).
    #[inline]
    pub fn trajectory<R: Rng>(&mut self, rng: &mut R, len: usize, out: &mut Vec<Step>) {
        self.trajectories(std::slice::from_mut(rng), &[len], std::slice::from_mut(out));
    }

    /// [`Self::trajectory`] for up to [`LANES`] trajectories at once (lane `i`: `rngs[i]`,
    /// `lens[i]` steps into `outs[i]`), walked side by side: the same steps.
    fn trajectories<R: Rng>(&mut self, rngs: &mut [R], lens: &[usize], outs: &mut [Vec<Step>]) {
        let Sampler {
            pattern,
            initial,
            policy,
            kernel,
            ..
        } = self;
        walk_lanes(
            pattern,
            initial,
            rngs,
            lens,
            outs,
            |s, lo, hi, u| policy.draw(s, lo, hi, u),
            |r, lo, hi, u| kernel.draw(r, lo, hi, u),
        );
    }

    /// [`Self::trajectories`] once every table is built (shared between threads).
    fn trajectories_built<R: Rng>(&self, rngs: &mut [R], lens: &[usize], outs: &mut [Vec<Step>]) {
        walk_built(
            self.pattern,
            &self.initial,
            &self.policy,
            &self.kernel,
            rngs,
            lens,
            outs,
        );
    }
}

/// [`walk_lanes`] with built tables `policy` and `kernel`.
fn walk_built<R: Rng>(
    pattern: &Pattern,
    initial: &AliasTables,
    policy: &LazyTables<'_>,
    kernel: &LazyTables<'_>,
    rngs: &mut [R],
    lens: &[usize],
    outs: &mut [Vec<Step>],
) {
    walk_lanes(
        pattern,
        initial,
        rngs,
        lens,
        outs,
        |s, lo, hi, u| policy.draw_built(s, lo, hi, u),
        |r, lo, hi, u| kernel.draw_built(r, lo, hi, u),
    );
}

/// The helper thread's side of [`two_sided_gradient`]: its own buffers and, for a kernel of
/// fewer than [`SPLIT_ALIAS_ENTRIES`] entries, its own copies of the policy's and the kernel's
/// alias tables (built from the same weights, so the same tables), so that what it writes
/// stays in its own cache. Larger kernels share one set of tables, built in halves.
#[derive(Clone, Debug)]
struct HelperSide<'a> {
    tables: Option<(LazyTables<'a>, LazyTables<'a>)>,
    /// The gradient batch's first group of trajectories, and its later ones (which this
    /// thread lends to the other).
    steps: Vec<Vec<Step>>,
    later: Vec<Vec<Step>>,
    buffers: Vec<Vec<f64>>,
    weights: StepWeights,
}

/// Trajectories walked side by side in one loop (see [`walk_lanes`]).
const LANES: usize = 4;

/// Up to [`LANES`] trajectories, lane `i` drawing `lens[i]` steps `s_0, a_0, s_0→s_1, ...`
/// into `outs[i]` from `rngs[i]`: `action(s, lo, hi, u)` and `next(r, lo, hi, u)` draw from row
/// `s` of the policy or row `r` of the kernel (entries `lo..hi`) with the 64-bit word `u`. Each
/// lane takes exactly the draws it would take alone (the lanes share nothing but the tables),
/// so the steps do not depend on which trajectories walk together; walked in lockstep, the
/// lanes' chains of dependent table lookups overlap instead of waiting on one another.
#[inline(always)]
fn walk_lanes<R: Rng>(
    pattern: &Pattern,
    initial: &AliasTables,
    rngs: &mut [R],
    lens: &[usize],
    outs: &mut [Vec<Step>],
    mut action: impl FnMut(usize, usize, usize, u64) -> usize,
    mut next: impl FnMut(usize, usize, usize, u64) -> usize,
) {
    let lanes = rngs.len();
    debug_assert!(lanes <= LANES && lens.len() == lanes && outs.len() == lanes);
    let ns = pattern.n_states();
    let (cols, ptr, na) = (pattern.cols(), pattern.row_ptr(), pattern.n_actions());
    let mut s = [0usize; LANES];
    for i in 0..lanes {
        outs[i].clear();
        outs[i].reserve(lens[i]);
        s[i] = initial.draw(0, ns, rngs[i].next_u64());
    }
    // Lane `i`'s next step (a macro, not a closure: the lanes' steps must inline into one
    // loop body for their lookups to overlap). Its index sums cannot overflow (each is an
    // entry of the pattern or one past it), so they wrap instead of paying an overflow
    // check on every step in builds that check.
    macro_rules! step {
        ($i:expr) => {{
            let i = $i;
            let si = s[i];
            let row0 = si.wrapping_mul(na);
            let a = action(si, row0, row0.wrapping_add(na), rngs[i].next_u64());
            let r = row0.wrapping_add(a);
            let (lo, hi) = (ptr[r], ptr[r.wrapping_add(1)]);
            let k = lo.wrapping_add(next(r, lo, hi, rngs[i].next_u64()));
            outs[i].push(Step {
                state: si as u32,
                action: a as u32,
                entry: k as u32,
            });
            s[i] = cols[k] as usize;
        }};
    }
    let common = lens.iter().copied().min().unwrap_or(0);
    if lanes == LANES {
        for _ in 0..common {
            for i in 0..LANES {
                step!(i);
            }
        }
    } else {
        for _ in 0..common {
            for i in 0..lanes {
                step!(i);
            }
        }
    }
    for i in 0..lanes {
        for _ in common..lens[i] {
            step!(i);
        }
    }
}

/// The RNG of trajectory `traj` of estimator call `call`.
pub fn stream(seed: u64, call: u64, traj: u64) -> ChaCha8Rng {
    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    key[8..16].copy_from_slice(&call.to_le_bytes());
    key[16..24].copy_from_slice(&traj.to_le_bytes());
    key[24..].copy_from_slice(b"rrl-traj");
    ChaCha8Rng::from_seed(key)
}

/// Trajectories per sequential group; groups run in parallel and are summed in order.
const GROUP: usize = 8;

/// Batches with fewer expected steps than this run sequentially.
const PARALLEL_MIN_STEPS: usize = 50_000;

/// Whether a batch is small enough to run on one thread (larger ones use the rayon pool).
pub(crate) fn small_batch(b: Batch) -> bool {
    b.trajectories * b.horizon < PARALLEL_MIN_STEPS
}

/// Whether a kernel pattern is small enough that its alias tables and projections stay on one
/// thread (larger ones use the rayon pool).
pub(crate) fn small_model(p: &Pattern) -> bool {
    p.nnz() < PARALLEL_ALIAS_ENTRIES
}

/// Batch size and horizon of one estimator.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Batch {
    /// Trajectories in the batch.
    pub trajectories: usize,
    /// Steps per trajectory.
    pub horizon: usize,
}

/// Shared settings of the estimators.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EstimatorSettings {
    /// Discount factor γ.
    pub gamma: f64,
    /// Truncated or random horizon.
    pub horizon_mode: HorizonMode,
    /// Occupancy convention factor (1, or `1 − γ` when normalized).
    pub scale: f64,
    /// Floor on `λ̂` entries before `∇f`, as a fraction of the total mass.
    pub floor: f64,
}

/// Runs `m` trajectories of estimator call `call`, each folded into a per-group accumulator of
/// length `dim` by `visit(steps, scratch, acc)`; returns the mean in the chosen convention
/// (`scale / m` times the sum) and the number of sampled transitions.
fn batch<F>(
    sampler: &mut Sampler<'_>,
    seed: u64,
    call: u64,
    b: Batch,
    s: &EstimatorSettings,
    dim: usize,
    visit: F,
) -> (Vec<f64>, u64)
where
    F: Fn(&[Step], &mut Vec<f64>, &mut [f64]) + Sync,
{
    // The groups' accumulators come from the sampler's buffers, and go back to them.
    let pool = std::sync::Mutex::new(std::mem::take(&mut sampler.buffers));
    let (parts, count) = batch_groups(
        sampler,
        seed,
        call,
        b,
        s,
        || match pool.lock() {
            Ok(mut pool) => zeroed_from(&mut pool, dim),
            Err(_) => vec![0.0; dim],
        },
        |steps, scratch, acc: &mut Vec<f64>| visit(steps, scratch, acc),
    );
    let mut pool = pool.into_inner().unwrap_or_default();
    let total = sum_parts(&mut pool, parts, dim, s.scale / b.trajectories as f64);
    sampler.buffers = pool;
    (total, count)
}

/// `factor` times the sum of the groups' accumulators `parts`, added in order into a zeroed
/// buffer from `pool` (the parts go back to it).
fn sum_parts(pool: &mut Vec<Vec<f64>>, parts: Vec<Vec<f64>>, dim: usize, factor: f64) -> Vec<f64> {
    let mut total = zeroed_from(pool, dim);
    add_parts(&mut total, pool, parts);
    total.iter_mut().for_each(|x| *x *= factor);
    total
}

/// Adds `parts` to `total` in order; the parts go back to `pool`.
fn add_parts(total: &mut [f64], pool: &mut Vec<Vec<f64>>, parts: Vec<Vec<f64>>) {
    for p in parts {
        for (t, x) in total.iter_mut().zip(&p) {
            *t += x;
        }
        if pool.len() < KEPT_BUFFERS {
            pool.push(p);
        }
    }
}

/// [`batch`] of trajectories already drawn (all `b.trajectories` of the call, in order):
/// the same groups, accumulators and sums, so the same bits.
fn fold_batch<F>(
    pool: &mut Vec<Vec<f64>>,
    trajectories: &[Vec<Step>],
    b: Batch,
    s: &EstimatorSettings,
    dim: usize,
    visit: F,
) -> (Vec<f64>, u64)
where
    F: Fn(&[Step], &mut Vec<f64>, &mut Vec<f64>),
{
    let (parts, count) = fold_groups(pool, trajectories, b, dim, visit);
    (
        sum_parts(pool, parts, dim, s.scale / b.trajectories as f64),
        count,
    )
}

/// Trajectories that start a batch's group, folded group by group ([`GROUP`] at a time)
/// into zeroed accumulators from `pool`; returns the groups' accumulators in order and the
/// transitions visited.
fn fold_groups<F>(
    pool: &mut Vec<Vec<f64>>,
    trajectories: &[Vec<Step>],
    b: Batch,
    dim: usize,
    visit: F,
) -> (Vec<Vec<f64>>, u64)
where
    F: Fn(&[Step], &mut Vec<f64>, &mut Vec<f64>),
{
    let mut count = 0;
    let parts = trajectories
        .chunks(GROUP)
        .map(|group| {
            let (acc, n) = fold_group(group, b, || zeroed_from(pool, dim), &visit);
            count += n;
            acc
        })
        .collect();
    (parts, count)
}

/// One group's trajectories folded in order into `new_acc()` by `visit(steps, scratch, acc)`;
/// returns the accumulator and the transitions visited.
fn fold_group<A>(
    trajectories: &[Vec<Step>],
    b: Batch,
    new_acc: impl FnOnce() -> A,
    visit: impl Fn(&[Step], &mut Vec<f64>, &mut A),
) -> (A, u64) {
    let mut acc = new_acc();
    let mut scratch = Vec::with_capacity(b.horizon + 1);
    let mut count = 0u64;
    for steps in trajectories {
        count += steps.len() as u64;
        visit(steps, &mut scratch, &mut acc);
    }
    (acc, count)
}

/// The length of a trajectory (steps kept) from its own stream: `H` truncated, `1 + H` with
/// `P(H ≥ h) = γ^h` for a random horizon.
fn trajectory_length(s: &EstimatorSettings, b: Batch, rng: &mut ChaCha8Rng) -> usize {
    match s.horizon_mode {
        HorizonMode::Truncated => b.horizon,
        HorizonMode::Random => {
            // P(H ≥ h) = γ^h; the trajectory keeps steps 0..=H.
            let u = 1.0 - crate::model::generators::uniform(rng);
            let h = if s.gamma > 0.0 {
                (u.ln() / s.gamma.ln()).floor()
            } else {
                0.0
            };
            (h.min(1e9) as usize) + 1
        }
    }
}

/// `draw(rngs, lens, outs)`: up to [`LANES`] trajectories at once.
type Draw<'d> = dyn FnMut(&mut [ChaCha8Rng], &[usize], &mut [Vec<Step>]) + 'd;

/// Draws trajectories `t0..t0 + out.len()` of estimator call `call` into `out`, [`LANES`] at
/// a time; returns the transitions sampled.
fn draw_range(
    seed: u64,
    call: u64,
    b: Batch,
    s: &EstimatorSettings,
    t0: usize,
    out: &mut [Vec<Step>],
    draw: &mut Draw<'_>,
) -> u64 {
    let mut count = 0;
    for (i, lanes) in out.chunks_mut(LANES).enumerate() {
        let first = t0 + i * LANES;
        let n = lanes.len();
        // On the stack, not the heap: a stream's state is written at every draw, and a heap
        // block can share its cache lines with another thread's (the unused lanes' streams are
        // made but never drawn from).
        let mut rngs: [ChaCha8Rng; LANES] =
            std::array::from_fn(|j| stream(seed, call, (first + j.min(n - 1)) as u64));
        let mut lens = [0usize; LANES];
        for (l, rng) in lens.iter_mut().zip(&mut rngs[..n]) {
            *l = trajectory_length(s, b, rng);
        }
        draw(&mut rngs[..n], &lens[..n], lanes);
        count += lens[..n].iter().map(|&l| l as u64).sum::<u64>();
    }
    count
}

/// The trajectories of one estimator call, drawn ahead of it (see [`Sampler::predraw`]).
#[derive(Debug)]
struct Drawn {
    call: u64,
    batch: Batch,
    trajectories: Vec<Vec<Step>>,
}

/// Runs `m` trajectories of estimator call `call` in groups of [`GROUP`], each group folding
/// its trajectories into an accumulator `new_acc()` by `visit(steps, scratch, acc)`; returns
/// the groups' accumulators in order and the number of sampled transitions. Trajectories the
/// sampler drew ahead for this call ([`Sampler::predraw`]) are visited instead of drawn.
fn batch_groups<A, N, F>(
    sampler: &mut Sampler<'_>,
    seed: u64,
    call: u64,
    b: Batch,
    s: &EstimatorSettings,
    new_acc: N,
    visit: F,
) -> (Vec<A>, u64)
where
    A: Send,
    N: Fn() -> A + Sync,
    F: Fn(&[Step], &mut Vec<f64>, &mut A) + Sync,
{
    let groups = b.trajectories.div_ceil(GROUP);
    let group_range = |g: usize| g * GROUP..((g + 1) * GROUP).min(b.trajectories);
    // Visits a group's trajectories in order.
    let fold = |trajectories: &[Vec<Step>]| fold_group(trajectories, b, &new_acc, &visit);
    // One group of trajectories, drawn by `draw`, then visited.
    let group = |g: usize, draw: &mut Draw<'_>| {
        let range = group_range(g);
        let mut steps: Vec<Vec<Step>> = (0..range.len()).map(|_| Vec::new()).collect();
        draw_range(seed, call, b, s, range.start, &mut steps, draw);
        fold(&steps)
    };
    let parts: Vec<(A, u64)> = if let Some(drawn) = sampler.take_drawn(call, b) {
        (0..groups)
            .map(|g| fold(&drawn.trajectories[group_range(g)]))
            .collect()
    } else if b.trajectories * b.horizon >= PARALLEL_MIN_STEPS {
        // Large batches build every alias table first and run their groups in parallel.
        sampler.kernel.build_all();
        sampler.policy.build_all();
        let shared = &*sampler;
        (0..groups)
            .into_par_iter()
            .map(|g| {
                group(g, &mut |rngs, lens, outs| {
                    shared.trajectories_built(rngs, lens, outs)
                })
            })
            .collect()
    } else {
        // Small ones stay on this thread (waking the pool costs more than the work) and build
        // the alias tables of the rows they reach.
        (0..groups)
            .map(|g| {
                group(g, &mut |rngs, lens, outs| {
                    sampler.trajectories(rngs, lens, outs)
                })
            })
            .collect()
    };
    let count = parts.iter().map(|p| p.1).sum();
    (parts.into_iter().map(|p| p.0).collect(), count)
}

/// The weights `w_h` of a batch's steps, made once (each trajectory of a batch shares them).
#[derive(Clone, Debug, Default)]
struct StepWeights {
    /// `w_0, w_1, ...` as [`weights`] makes them, as far as the batch's trajectories go;
    /// `None` when every weight is 1 (a random horizon).
    table: Option<Vec<f64>>,
}

impl StepWeights {
    /// Remakes the weights for batch `b` (kept when they are already those).
    fn set(&mut self, s: &EstimatorSettings, b: Batch) {
        match s.horizon_mode {
            HorizonMode::Random => self.table = None,
            HorizonMode::Truncated => {
                let t = self.table.get_or_insert_with(Vec::new);
                // A longer table of the same γ starts with the same products.
                if t.len() < b.horizon || t.get(1) != Some(&s.gamma) {
                    t.clear();
                    t.extend(weights(s, b.horizon));
                }
            }
        }
    }

    /// The first `len` weights, or `None` if every weight is 1. A truncated trajectory is
    /// never longer than its batch's horizon.
    fn table(&self, len: usize) -> Option<&[f64]> {
        self.table.as_ref().map(|t| &t[..len])
    }
}

/// Weight of step `h`: `γ^h` truncated, 1 with a random horizon.
fn weights(s: &EstimatorSettings, len: usize) -> impl Iterator<Item = f64> + '_ {
    let g = match s.horizon_mode {
        HorizonMode::Truncated => s.gamma,
        HorizonMode::Random => 1.0,
    };
    (0..len).scan(1.0, move |w, _| {
        let out = *w;
        *w *= g;
        Some(out)
    })
}

/// `λ̂ = (1/m) Σ_i Σ_h w_h e_{(s_h,a_h)}` in the chosen convention; returns it and the
/// transitions sampled.
pub fn occupancy_estimate(
    sampler: &mut Sampler<'_>,
    seed: u64,
    call: u64,
    b: Batch,
    s: &EstimatorSettings,
    shape: Shape,
) -> (Vec<f64>, u64) {
    let mut w = StepWeights::default();
    w.set(s, b);
    batch(sampler, seed, call, b, s, shape.len(), |steps, _, acc| {
        visit_occupancy(&w, shape.n_actions, steps, acc)
    })
}

/// Adds one trajectory's `Σ_h w_h e_{(s_h,a_h)}` to `acc`.
#[inline]
fn visit_occupancy(w: &StepWeights, na: usize, steps: &[Step], acc: &mut [f64]) {
    match w.table(steps.len()) {
        Some(w) => {
            for (st, &wh) in steps.iter().zip(w) {
                acc[st.state as usize * na + st.action as usize] += wh;
            }
        }
        None => {
            for st in steps {
                acc[st.state as usize * na + st.action as usize] += 1.0;
            }
        }
    }
}

/// `r̂ = ∇f(max(λ̂, δ))` with `δ = floor × total mass` (SPEC §4).
pub fn pseudo_cost_estimate(
    utility: &dyn Utility,
    shape: Shape,
    lambda_hat: &[f64],
    s: &EstimatorSettings,
    out: &mut [f64],
) -> Result<(), UtilityError> {
    let mass = s.scale / (1.0 - s.gamma);
    let delta = s.floor * mass;
    let floored: Vec<f64> = lambda_hat.iter().map(|&x| x.max(delta)).collect();
    utility.pseudo_cost(shape, &floored, out)
}

/// Discounted reward-to-go `G_j = Σ_{h ≥ j} w_h (r̂(s_h, a_h) + c(s_h, a_h, s_{h+1}) − b)`
/// along a trajectory, in `out` (`c` the costs on transitions, where there are any; `b` a
/// scalar baseline, 0 for the plain score function: subtracting it from every step takes
/// `b Σ_{h ≥ j} w_h` off each reward-to-go, e.g. `γ^j b (1 − γ^{H−j})/(1 − γ)` truncated).
fn returns_to_go(
    steps: &[Step],
    r: &[f64],
    entry_cost: Option<&[f64]>,
    na: usize,
    w: &StepWeights,
    baseline: f64,
    out: &mut Vec<f64>,
) {
    let step_cost = |st: &Step| {
        r[st.state as usize * na + st.action as usize]
            + entry_cost.map_or(0.0, |c| c[st.entry as usize])
    };
    out.clear();
    out.resize(steps.len(), 0.0);
    match w.table(steps.len()) {
        // `w_h · (cost − b)`, with `w_h = 1` where every weight is 1.
        Some(w) if baseline == 0.0 => {
            for ((o, st), wh) in out.iter_mut().zip(steps).zip(w) {
                *o = wh * step_cost(st);
            }
        }
        Some(w) => {
            for ((o, st), wh) in out.iter_mut().zip(steps).zip(w) {
                *o = wh * (step_cost(st) - baseline);
            }
        }
        None if baseline == 0.0 => {
            for (o, st) in out.iter_mut().zip(steps) {
                *o = step_cost(st);
            }
        }
        None => {
            for (o, st) in out.iter_mut().zip(steps) {
                *o = step_cost(st) - baseline;
            }
        }
    }
    // `G_j = term_j + G_{j+1}` from the end back, the running sum kept in a register rather
    // than read back from the slot just written.
    if let Some((last, rest)) = out.split_last_mut() {
        let mut acc = *last;
        for o in rest.iter_mut().rev() {
            acc += *o;
            *o = acc;
        }
    }
}

/// The scalar baseline of SPEC §6's `baseline` estimator: `r̄ = Σ λ̂ r̂ / Σ λ̂` from the
/// occupancy batch's `λ̂` and the pseudo-cost `r̂` at it (0 when `λ̂` has no mass).
pub fn scalar_baseline(lambda_hat: &[f64], r_hat: &[f64]) -> f64 {
    let mass: f64 = lambda_hat.iter().sum();
    if mass > 0.0 {
        lambda_hat
            .iter()
            .zip(r_hat)
            .map(|(l, r)| l * r)
            .sum::<f64>()
            / mass
    } else {
        0.0
    }
}

/// A score-function batch: `add(steps, G, acc)` receives each trajectory with its discounted
/// reward-to-go `G_j = Σ_{h ≥ j} w_h (r̂(s_h, a_h) − b)` (`b` the baseline, 0 for none).
#[allow(clippy::too_many_arguments)]
fn score_batch<F>(
    sampler: &mut Sampler<'_>,
    seed: u64,
    call: u64,
    b: Batch,
    s: &EstimatorSettings,
    dim: usize,
    r_hat: &[f64],
    baseline: f64,
    na: usize,
    add: F,
) -> (Vec<f64>, u64)
where
    F: Fn(&[Step], &[f64], &mut [f64]) + Sync,
{
    let entry_cost = sampler.entry_cost.clone();
    let mut w = StepWeights::default();
    w.set(s, b);
    batch(sampler, seed, call, b, s, dim, |steps, ret, acc| {
        returns_to_go(steps, r_hat, entry_cost.as_deref(), na, &w, baseline, ret);
        add(steps, ret, acc);
    })
}

/// `ĝ_θ = (1/m) Σ_i Σ_j ∇log π(a_j|s_j) Σ_{h≥j} w_h (r̂(s_h,a_h) − b)`, scaled to the
/// convention; `baseline` is `b` (0: the paper's score function; [`scalar_baseline`]: the
/// `baseline` estimator, unbiased for every direction tangent to the policy simplex).
#[allow(clippy::too_many_arguments)]
pub fn policy_gradient_estimate(
    sampler: &mut Sampler<'_>,
    seed: u64,
    call: u64,
    b: Batch,
    s: &EstimatorSettings,
    policy: &dyn PolicyParameterization,
    theta: &[f64],
    pi: &[f64],
    r_hat: &[f64],
    baseline: f64,
) -> (Vec<f64>, u64) {
    let na = policy.shape().n_actions;
    score_batch(
        sampler,
        seed,
        call,
        b,
        s,
        policy.n_params(),
        r_hat,
        baseline,
        na,
        |steps, ret, acc| add_policy_score(policy, theta, pi, steps, ret, acc),
    )
}

/// Adds one trajectory's `Σ_j ∇log π(a_j|s_j) G_j` to `acc` (`ret` its rewards-to-go).
#[inline]
fn add_policy_score(
    policy: &dyn PolicyParameterization,
    theta: &[f64],
    pi: &[f64],
    steps: &[Step],
    ret: &[f64],
    acc: &mut [f64],
) {
    policy.add_action_scores(theta, pi, steps, ret, acc);
}

/// `ĝ_ξ = (1/m) Σ_i Σ_j ∇log p(s_{j+1}|s_j,a_j) Σ_{h≥j+1} w_h (r̂(s_h,a_h) − b)`, scaled to
/// the convention (`baseline` is `b`, as in [`policy_gradient_estimate`]). With costs on
/// transitions the transition `j` also pays its own cost, so its score weighs
/// `w_j c(s_j,a_j,s_{j+1})` too.
#[allow(clippy::too_many_arguments)]
pub fn kernel_gradient_estimate(
    sampler: &mut Sampler<'_>,
    seed: u64,
    call: u64,
    b: Batch,
    s: &EstimatorSettings,
    kernel: &dyn KernelParameterization,
    xi: &[f64],
    r_hat: &[f64],
    baseline: f64,
    na: usize,
) -> (Vec<f64>, u64) {
    let entry_cost = sampler.entry_cost.clone();
    score_batch(
        sampler,
        seed,
        call,
        b,
        s,
        kernel.n_params(),
        r_hat,
        baseline,
        na,
        |steps, ret, acc| add_kernel_score(kernel, xi, entry_cost.as_deref(), s, steps, ret, acc),
    )
}

/// Adds one trajectory's `Σ_j ∇log p(s_{j+1}|s_j,a_j) (G_{j+1} + w_j c_j)` to `acc` (`ret`
/// its rewards-to-go, `c` the costs on transitions if any).
#[inline]
fn add_kernel_score(
    kernel: &dyn KernelParameterization,
    xi: &[f64],
    entry_cost: Option<&[f64]>,
    s: &EstimatorSettings,
    steps: &[Step],
    ret: &[f64],
    acc: &mut [f64],
) {
    match entry_cost {
        None => {
            let n = steps.len().saturating_sub(1);
            kernel.add_transition_scores(xi, &steps[..n], ret.get(1..).unwrap_or_default(), acc);
        }
        Some(c) => {
            for (j, w) in weights(s, steps.len()).enumerate() {
                let k = steps[j].entry as usize;
                let later = ret.get(j + 1).copied().unwrap_or(0.0);
                kernel.add_score(xi, k, later + w * c[k], acc);
            }
        }
    }
}

/// Which score-function gradient [`two_sided_gradient`] estimates: `∇_θ` of a policy or
/// `∇_ξ` of a kernel, at the parameters the sampler draws from.
#[derive(Clone, Copy)]
pub(crate) enum ScoreOf<'x> {
    /// [`policy_gradient_estimate`]'s `ĝ_θ` (`pi` the policy at `theta`).
    Policy {
        policy: &'x dyn PolicyParameterization,
        theta: &'x [f64],
        pi: &'x [f64],
    },
    /// [`kernel_gradient_estimate`]'s `ĝ_ξ`.
    Kernel {
        kernel: &'x dyn KernelParameterization,
        xi: &'x [f64],
    },
}

impl ScoreOf<'_> {
    fn dim(&self) -> usize {
        match self {
            ScoreOf::Policy { policy, .. } => policy.n_params(),
            ScoreOf::Kernel { kernel, .. } => kernel.n_params(),
        }
    }
}

/// An estimate and the transitions sampled for it.
pub(crate) type Estimate = (Vec<f64>, u64);

/// What one side of [`two_sided_gradient`] gives the other (`r̂` and the baseline; the
/// gradient batch's later trajectories), or `None` when the giving side failed (or unwound)
/// before it had it.
type Handoff<T> = std::sync::OnceLock<Option<T>>;

/// Publishes `None` on drop unless a value was published first, so the side waiting on it
/// never waits for ever.
struct Publish<'h, T>(&'h Handoff<T>);

impl<T> Drop for Publish<'_, T> {
    fn drop(&mut self) {
        let _ = self.0.set(None);
    }
}

/// Waits, spinning, for the other side's hand-off.
fn wait_for<T>(handoff: &Handoff<T>) -> &Option<T> {
    let mut spins = 0u32;
    loop {
        if let Some(v) = handoff.get() {
            return v;
        }
        spins = spins.wrapping_add(1);
        if spins.is_multiple_of(4096) {
            std::thread::yield_now();
        } else {
            std::hint::spin_loop();
        }
    }
}

/// One score-function gradient estimate of Algorithm 1 (an occupancy batch, then a
/// gradient batch weighted by the pseudo-cost at its `λ̂`) on two threads: this thread draws
/// the occupancy batch `calls[0]`, folds `λ̂` and hands it to `cost`, which returns `r̂` and
/// the baseline; meanwhile `duo`'s helper draws the gradient batch `calls[1]` (its later
/// groups of trajectories first, which it hands over) from its own copy of the alias tables
/// (or from shared ones, for a large kernel). Once `r̂` is there, the helper folds the first
/// half of the batch's groups and this thread the later ones. The groups, accumulators and
/// sums are those of [`occupancy_estimate`] and [`policy_gradient_estimate`] or
/// [`kernel_gradient_estimate`] on one thread, so the results are the same bits; only `r̂`,
/// the later trajectories and the helper's group sums cross between the threads. Returns `λ̂`
/// and the gradient, each with the transitions sampled for it, or `cost`'s error. Meant for
/// batches and models too small for the rayon pool.
#[allow(clippy::too_many_arguments)]
pub(crate) fn two_sided_gradient<E>(
    sampler: &mut Sampler<'_>,
    duo: &mut crate::duo::Duo,
    seed: u64,
    s: &EstimatorSettings,
    calls: [(u64, Batch); 2],
    shape: Shape,
    cost: impl FnOnce(&[f64]) -> Result<(Vec<f64>, f64), E>,
    score: ScoreOf<'_>,
) -> Result<(Estimate, Estimate), E> {
    let Sampler {
        pattern,
        initial,
        policy,
        kernel,
        entry_cost,
        buffers,
        steps,
        step_weights: this_weights,
        helper,
        ..
    } = sampler;
    let (pattern, initial): (&Pattern, &AliasTables) = (pattern, initial);
    // A large kernel's tables are built once, in halves, and read by both threads (a copy
    // each would cost each thread the whole build); a small one's are built by each thread
    // into its own copy (its build is short, and what a thread writes stays in its cache).
    let shared = kernel.weights.len() >= SPLIT_ALIAS_ENTRIES;
    let HelperSide {
        tables: h_tables,
        steps: h_steps,
        later: h_later,
        buffers: h_buffers,
        weights: h_weights,
    } = &mut **helper.get_or_insert_with(|| {
        Box::new(HelperSide {
            tables: (!shared).then(|| (policy.clone(), kernel.clone())),
            steps: Vec::new(),
            later: Vec::new(),
            buffers: Vec::new(),
            weights: StepWeights::default(),
        })
    });
    let (mut this_tables, mut helper_tables) = match h_tables {
        Some((h_policy, h_kernel)) if !shared => (
            SideTables::Builds(policy, kernel),
            SideTables::Builds(h_policy, h_kernel),
        ),
        _ => {
            kernel.build_all_split(duo);
            policy.build_all();
            let (policy, kernel) = (&*policy, &*kernel);
            (
                SideTables::Reads(policy, kernel),
                SideTables::Reads(policy, kernel),
            )
        }
    };
    let entry_cost = entry_cost.as_deref();
    let na = shape.n_actions;
    let ((c1, b1), (c2, b2)) = (calls[0], calls[1]);
    this_weights.set(s, b1);
    h_weights.set(s, b2);
    let (this_weights, h_weights) = (&*this_weights, &*h_weights);
    let dim = score.dim();
    // The gradient batch's first groups (half of them, rounded up) stay with the helper; its
    // later ones go to this thread, which folds them once it has `r̂`.
    let first = (b2.trajectories.div_ceil(GROUP).div_ceil(2) * GROUP).min(b2.trajectories);
    let handoff: Handoff<(Vec<f64>, f64)> = Handoff::new();
    let later: Handoff<Vec<Vec<Step>>> = Handoff::new();
    let mut later_buffers = std::mem::take(h_later);
    let occupancy_side = || {
        let publish = Publish(&handoff);
        let (policy, kernel) = this_tables.ready();
        steps.resize_with(b1.trajectories, Vec::new);
        draw_range(seed, c1, b1, s, 0, steps, &mut |rngs, lens, outs| {
            walk_built(pattern, initial, policy, kernel, rngs, lens, outs)
        });
        let (lam, n) = fold_batch(buffers, steps, b1, s, shape.len(), |st, _, acc| {
            visit_occupancy(this_weights, na, st, acc)
        });
        let (r_hat, baseline) = cost(&lam)?;
        let _ = publish.0.set(Some((r_hat, baseline)));
        let Some((r_hat, baseline)) = handoff.get().and_then(Option::as_ref) else {
            unreachable!("just published")
        };
        let second = match wait_for(&later) {
            Some(trajectories) => fold_groups(
                buffers,
                trajectories,
                b2,
                dim,
                score_visit(score, entry_cost, na, s, h_weights, r_hat, *baseline),
            ),
            None => (Vec::new(), 0),
        };
        Ok((lam, n, second))
    };
    let gradient_side = || {
        let publish = Publish(&later);
        let (h_policy, h_kernel) = helper_tables.ready();
        let draw = |t0: usize, out: &mut [Vec<Step>]| {
            draw_range(seed, c2, b2, s, t0, out, &mut |rngs, lens, outs| {
                walk_built(pattern, initial, h_policy, h_kernel, rngs, lens, outs)
            })
        };
        // The second group first, so this thread can fold it while the first is drawn.
        later_buffers.resize_with(b2.trajectories - first, Vec::new);
        draw(first, &mut later_buffers);
        let _ = publish.0.set(Some(std::mem::take(&mut later_buffers)));
        h_steps.resize_with(first, Vec::new);
        draw(0, h_steps);
        let (r_hat, baseline) = wait_for(&handoff).as_ref()?;
        Some(fold_groups(
            h_buffers,
            h_steps,
            b2,
            dim,
            score_visit(score, entry_cost, na, s, h_weights, r_hat, *baseline),
        ))
    };
    let (occupancy, gradient) = duo.join(occupancy_side, gradient_side);
    if let Some(Some(trajectories)) = later.into_inner() {
        *h_later = trajectories;
    }
    let (lam, n1, second) = occupancy?;
    // The occupancy side published `r̂` (it returned `Ok`), so the helper folded.
    let (parts, n2) = gradient.expect("the gradient side folds once r̂ is published");
    let (later_parts, n3) = second;
    // The groups' sum in order, as [`sum_parts`] adds them; each side's accumulators go back
    // to its own pool.
    let mut grad = zeroed_from(buffers, dim);
    add_parts(&mut grad, h_buffers, parts);
    add_parts(&mut grad, buffers, later_parts);
    let factor = s.scale / b2.trajectories as f64;
    grad.iter_mut().for_each(|x| *x *= factor);
    Ok(((lam, n1), (grad, n2 + n3)))
}

/// Folds one trajectory into a score-function gradient: its rewards-to-go at the pseudo-cost
/// `r_hat` (less `baseline`), then the scores of `score` weighted by them.
fn score_visit<'v>(
    score: ScoreOf<'v>,
    entry_cost: Option<&'v [f64]>,
    na: usize,
    s: &'v EstimatorSettings,
    w: &'v StepWeights,
    r_hat: &'v [f64],
    baseline: f64,
) -> impl Fn(&[Step], &mut Vec<f64>, &mut Vec<f64>) + 'v {
    move |st, ret, acc| {
        returns_to_go(st, r_hat, entry_cost, na, w, baseline, ret);
        match score {
            ScoreOf::Policy { policy, theta, pi } => {
                add_policy_score(policy, theta, pi, st, ret, acc)
            }
            ScoreOf::Kernel { kernel, xi } => {
                add_kernel_score(kernel, xi, entry_cost, s, st, ret, acc)
            }
        }
    }
}

/// The alias tables one side of [`two_sided_gradient`] draws from: its own, which it brings
/// up to date itself, or tables both sides read.
enum SideTables<'t, 'a> {
    Builds(&'t mut LazyTables<'a>, &'t mut LazyTables<'a>),
    Reads(&'t LazyTables<'a>, &'t LazyTables<'a>),
}

impl<'a> SideTables<'_, 'a> {
    /// The policy's and the kernel's tables, every row built.
    fn ready(&mut self) -> (&LazyTables<'a>, &LazyTables<'a>) {
        match self {
            SideTables::Builds(policy, kernel) => {
                policy.build_all();
                kernel.build_all();
                (policy, kernel)
            }
            SideTables::Reads(policy, kernel) => (policy, kernel),
        }
    }
}

/// Sampled transitions counted per pattern entry, stored sparsely: the visited entries in
/// increasing order with their counts `N(s,a,s')` (SPEC §6, `model-based`).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct TransitionCounts {
    entries: Vec<(u32, u64)>,
}

impl TransitionCounts {
    /// Counts the pattern entries in `visited` (in any order) of a pattern with `nnz` entries:
    /// through a dense count array when the pattern is small beside the sample, else by
    /// sorting (the same counts either way).
    pub fn count(visited: Vec<u32>, nnz: usize) -> Self {
        if nnz > 4 * visited.len() {
            return Self::from_entries(visited);
        }
        let mut dense = vec![0u64; nnz];
        for &k in &visited {
            dense[k as usize] += 1;
        }
        TransitionCounts {
            entries: (0..nnz as u32).zip(dense).filter(|&(_, n)| n > 0).collect(),
        }
    }

    /// Counts the pattern entries in `visited` (in any order), by sorting.
    pub fn from_entries(mut visited: Vec<u32>) -> Self {
        visited.sort_unstable();
        let mut entries: Vec<(u32, u64)> = Vec::new();
        for k in visited {
            match entries.last_mut() {
                Some((last, n)) if *last == k => *n += 1,
                _ => entries.push((k, 1)),
            }
        }
        TransitionCounts { entries }
    }

    /// The visited entries and their counts, in increasing entry order.
    pub fn entries(&self) -> &[(u32, u64)] {
        &self.entries
    }

    /// Transitions counted.
    pub fn total(&self) -> u64 {
        self.entries.iter().map(|e| e.1).sum()
    }

    /// The counts of both (`N = N₁ + N₂`).
    pub fn merged(&self, other: &TransitionCounts) -> TransitionCounts {
        let (a, b) = (&self.entries, &other.entries);
        let mut entries = Vec::with_capacity(a.len() + b.len());
        let (mut i, mut j) = (0, 0);
        while i < a.len() || j < b.len() {
            let next = match (a.get(i), b.get(j)) {
                (Some(x), Some(y)) if x.0 == y.0 => {
                    i += 1;
                    j += 1;
                    (x.0, x.1 + y.1)
                }
                (Some(x), Some(y)) if x.0 < y.0 => {
                    i += 1;
                    *x
                }
                (Some(x), None) => {
                    i += 1;
                    *x
                }
                (_, Some(y)) => {
                    j += 1;
                    *y
                }
                (None, None) => unreachable!("the loop condition"),
            };
            entries.push(next);
        }
        TransitionCounts { entries }
    }

    /// The maximum-likelihood kernel over `pattern` into `out`: `P̂(s'|s,a) = N(s,a,s')/N(s,a)`,
    /// and the uniform distribution over the row's listed next states where `N(s,a) = 0`.
    pub fn plug_in_kernel(&self, pattern: &Pattern, out: &mut [f64]) {
        let ptr = pattern.row_ptr();
        let mut next = 0; // the first count not yet placed
        for r in 0..ptr.len().saturating_sub(1) {
            let (lo, hi) = (ptr[r], ptr[r + 1]);
            let start = next;
            while next < self.entries.len() && (self.entries[next].0 as usize) < hi {
                next += 1;
            }
            let row = &self.entries[start..next];
            let o = &mut out[lo..hi];
            if row.is_empty() {
                o.fill(1.0 / (hi - lo).max(1) as f64);
            } else {
                let n: u64 = row.iter().map(|e| e.1).sum();
                o.fill(0.0);
                for &(k, c) in row {
                    o[k as usize - lo] = c as f64 / n as f64;
                }
            }
        }
    }
}

/// The transitions of one batch of trajectories (every step's `s → s'`, in both horizon
/// modes), counted per pattern entry; returns the counts and the transitions sampled.
pub fn transition_counts(
    sampler: &mut Sampler<'_>,
    seed: u64,
    call: u64,
    b: Batch,
    s: &EstimatorSettings,
) -> (TransitionCounts, u64) {
    let (parts, count) = batch_groups(
        sampler,
        seed,
        call,
        b,
        s,
        Vec::new,
        |steps, _, acc: &mut Vec<u32>| acc.extend(steps.iter().map(|st| st.entry)),
    );
    let nnz = sampler.pattern.nnz();
    (TransitionCounts::count(parts.concat(), nnz), count)
}

/// The `model-based` estimator (SPEC §6): Theorem 1 at `(π, P̂)` for the kernel `P̂`
/// estimated from sampled transitions ([`TransitionCounts::plug_in_kernel`]), with a workspace
/// reused across calls. It reads only the counts, `π` and `ρ`, never the kernel's values.
#[derive(Clone, Debug, Default)]
pub struct ModelBased {
    p_hat: Vec<f64>,
}

impl ModelBased {
    /// `F`, `∇_θ F` and `∇_ξ F` at `(π_θ, P̂)` for `P̂` of `counts` (the kernel gradient by the
    /// parameterization's chain rule at `ξ`), with `f` taken at `max(λ, δ)` (`floor`).
    #[allow(clippy::too_many_arguments)]
    pub fn gradients(
        &mut self,
        problem: &Problem,
        ws: &mut ProblemWorkspace,
        theta: &[f64],
        xi: &[f64],
        counts: &TransitionCounts,
        floor: f64,
        g_theta: &mut [f64],
        g_xi: &mut [f64],
    ) -> Result<f64, EvalError> {
        let pattern = problem.kernel.pattern();
        self.p_hat.resize(pattern.nnz(), 0.0);
        counts.plug_in_kernel(pattern, &mut self.p_hat);
        problem.gradients_at_kernel(ws, theta, xi, &self.p_hat, floor, g_theta, g_xi)
    }

    /// The estimate from the counts of an occupancy batch `c1` and a gradient batch `c2`:
    /// `g(P̂_{B₁∪B₂})`, or with `jackknife` `2 g(P̂_{B₁∪B₂}) − ½ [g(P̂_{B₁}) + g(P̂_{B₂})]`,
    /// which removes the `O(1/m)` part of the bias. Returns `(ĝ_θ, ĝ_ξ)`.
    #[allow(clippy::too_many_arguments)]
    pub fn estimate(
        &mut self,
        problem: &Problem,
        ws: &mut ProblemWorkspace,
        theta: &[f64],
        xi: &[f64],
        c1: &TransitionCounts,
        c2: &TransitionCounts,
        jackknife: bool,
        floor: f64,
    ) -> Result<(Vec<f64>, Vec<f64>), EvalError> {
        let (np, nk) = (problem.policy.n_params(), problem.kernel.n_params());
        let (mut gt, mut gx) = (vec![0.0; np], vec![0.0; nk]);
        self.gradients(
            problem,
            ws,
            theta,
            xi,
            &c1.merged(c2),
            floor,
            &mut gt,
            &mut gx,
        )?;
        if jackknife {
            gt.iter_mut().chain(gx.iter_mut()).for_each(|g| *g *= 2.0);
            let (mut ht, mut hx) = (vec![0.0; np], vec![0.0; nk]);
            for c in [c1, c2] {
                self.gradients(problem, ws, theta, xi, c, floor, &mut ht, &mut hx)?;
                for (g, h) in gt.iter_mut().zip(&ht).chain(gx.iter_mut().zip(&hx)) {
                    *g -= 0.5 * h;
                }
            }
        }
        Ok((gt, gx))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::generators::uniform;

    /// Counts, their merge and the plug-in kernel on a hand-checked example.
    #[test]
    fn counts_merge_and_plug_in() {
        // Two states, one action: rows 0 -> {0, 1}, 1 -> {1} (entries 0, 1 | 2).
        let pattern = Pattern::new(2, 1, vec![0, 2, 3], vec![0, 1, 1]);
        let a = TransitionCounts::from_entries(vec![1, 0, 1, 1]);
        assert_eq!(a.entries(), &[(0, 1), (1, 3)]);
        let b = TransitionCounts::from_entries(vec![2, 1]);
        assert_eq!(
            TransitionCounts::count(vec![1, 0, 1, 1], 3),
            a,
            "dense counting"
        );
        assert_eq!(TransitionCounts::count(vec![2, 1], 30), b, "sorting");
        let m = a.merged(&b);
        assert_eq!(m.entries(), &[(0, 1), (1, 4), (2, 1)]);
        assert_eq!(m.total(), 6);
        let mut k = vec![9.0; 3];
        a.plug_in_kernel(&pattern, &mut k);
        assert_eq!(
            k,
            vec![0.25, 0.75, 1.0],
            "row 1 unvisited: uniform over its one entry"
        );
        TransitionCounts::default().plug_in_kernel(&pattern, &mut k);
        assert_eq!(k, vec![0.5, 0.5, 1.0]);
    }

    /// The branchless construction of short rows gives the vector construction's table bit
    /// for bit: rows of 1 to 64 entries with zeros, ties and uniform weights.
    #[test]
    fn small_tables_equal_vector_tables() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let (mut small, mut large, mut p) = (Vec::new(), Vec::new(), Vec::new());
        for case in 0..4000 {
            let n = 1 + case % SMALL_TABLE;
            let w: Vec<f64> = (0..n)
                .map(|i| match case % 4 {
                    0 => 1.0,
                    1 if i % 3 == 0 => 0.0,
                    2 => (uniform(&mut rng) * 4.0).floor() / 4.0 + 0.25,
                    _ => uniform(&mut rng),
                })
                .collect();
            let (mut t1, mut a1) = (vec![0.0; n], vec![0u32; n]);
            let (mut t2, mut a2) = (vec![0.0; n], vec![0u32; n]);
            vose_small(&w, &mut t1, &mut a1);
            p.resize(n, 0.0);
            vose(&w, &mut t2, &mut a2, &mut small, &mut large, &mut p[..n]);
            let bits = |t: &[f64]| t.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!((bits(&t1), &a1), (bits(&t2), &a2), "case {case}: {w:?}");
        }
    }

    /// Rows built four at a time side by side get the tables each row gets alone: patterns
    /// of short rows, with a long row (built alone) among them, zeros and ties.
    #[test]
    fn rows_built_side_by_side_equal_rows_built_alone() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for case in 0..300 {
            let rows = 1 + case % 23;
            let mut ptr = vec![0usize];
            for r in 0..rows {
                let len = if case % 7 == 3 && r == rows / 2 {
                    SMALL_TABLE + 5
                } else {
                    1 + (uniform(&mut rng) * 12.0) as usize
                };
                ptr.push(ptr[r] + len);
            }
            let mut w: Vec<f64> = (0..ptr[rows])
                .map(|i| match (case + i) % 5 {
                    0 => 0.0,
                    1 => 0.5,
                    _ => uniform(&mut rng),
                })
                .collect();
            for r in 0..rows {
                // A row of zeros is no distribution: give it one positive weight.
                if w[ptr[r]..ptr[r + 1]].iter().all(|&x| x == 0.0) {
                    w[ptr[r]] = 1.0;
                }
            }
            let built = AliasTables::build_rows(&w, &ptr);
            let (mut small, mut large, mut p) = (Vec::new(), Vec::new(), Vec::new());
            let (mut t, mut a) = (vec![0.0; w.len()], vec![0u32; w.len()]);
            for r in 0..rows {
                let (lo, hi) = (ptr[r], ptr[r + 1]);
                p.resize(hi - lo, 0.0);
                vose(
                    &w[lo..hi],
                    &mut t[lo..hi],
                    &mut a[lo..hi],
                    &mut small,
                    &mut large,
                    &mut p,
                );
            }
            let bits = |t: &[f64]| t.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(
                (bits(&built.threshold), &built.alias),
                (bits(&t), &a),
                "case {case}: rows {ptr:?}"
            );
        }
    }

    /// Tables built row by row as trajectories reach them draw what tables built all at once
    /// draw (the parallel path), before and after the kernel and the policy are replaced; and
    /// trajectories walked side by side take the steps they take one at a time.
    #[test]
    fn lazy_tables_draw_what_full_tables_draw() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (ns, na) = (12, 3);
        let pattern = Pattern::dense(ns, na);
        let mut weights = |n: usize| -> Vec<f64> { (0..n).map(|_| uniform(&mut rng)).collect() };
        let (k1, k2) = (weights(ns * na * ns), weights(ns * na * ns));
        let (p1, p2) = (weights(ns * na), weights(ns * na));
        let initial = weights(ns);
        let mut lazy = Sampler::new(&pattern, &k1, &p1, &initial);
        for (k, p) in [(&k1, &p1), (&k2, &p1), (&k2, &p2)] {
            lazy.set_kernel(k);
            lazy.set_policy(p);
            let mut full = Sampler::new(&pattern, k, p, &initial);
            full.kernel.build_all();
            full.policy.build_all();
            let key = |v: &[Step]| -> Vec<(u32, u32, u32)> {
                v.iter().map(|s| (s.state, s.action, s.entry)).collect()
            };
            // Lanes of unequal lengths (as with random horizons), walked side by side.
            let lens = [30, 7, 30, 1];
            let mut lanes: Vec<Vec<Step>> = vec![Vec::new(); LANES];
            for t0 in (0..20).step_by(LANES) {
                let mut rngs: Vec<_> = (0..LANES).map(|i| stream(1, 2, t0 + i as u64)).collect();
                full.trajectories_built(&mut rngs, &lens, &mut lanes);
                for (i, b) in lanes.iter().enumerate() {
                    let t = t0 + i as u64;
                    let mut a = Vec::new();
                    lazy.trajectory(&mut stream(1, 2, t), lens[i], &mut a);
                    assert_eq!(key(&a), key(b), "trajectory {t}");
                }
            }
        }
    }
}
