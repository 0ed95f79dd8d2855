//! Row-level primitives shared by the polyhedral sets: sorting a row by the objective, the
//! greedy worst cases of an L1 or L∞ row, their piecewise-linear value curves in the radius,
//! and exact projections onto a box-constrained simplex.
//!
//! Entries are addressed by their index `k` in the pattern; `v` is indexed by next state.

use crate::ambiguity::KernelRows;

/// Fills `idx` with the entries of `row` sorted by ascending `v[cols[k]]`. With `order` (every
/// state sorted by ascending `v`) a dense row is read off it in linear time.
pub(crate) fn sorted_row(
    row: std::ops::Range<usize>,
    cols: &[u32],
    n_states: usize,
    v: &[f64],
    order: Option<&[u32]>,
    idx: &mut Vec<usize>,
) {
    idx.clear();
    match order {
        Some(ord) if row.len() == n_states && ord.len() == n_states => {
            // A dense row lists every state in index order: entry = start + state.
            idx.extend(ord.iter().map(|&c| row.start + c as usize));
        }
        _ => {
            idx.extend(row);
            idx.sort_unstable_by(|&i, &j| v[cols[i] as usize].total_cmp(&v[cols[j] as usize]));
        }
    }
}

/// `⟨p0_row, v⟩` and a copy of the nominal row into `out`.
#[inline]
pub(crate) fn nominal_row(
    row: std::ops::Range<usize>,
    cols: &[u32],
    v: &[f64],
    p0: &[f64],
    out: &mut KernelRows<'_>,
) -> f64 {
    out[row.clone()].copy_from_slice(&p0[row.clone()]);
    dot_row(row, cols, v, p0)
}

/// `⟨p_row, v⟩` over a row's entries.
#[inline]
pub(crate) fn dot_row(row: std::ops::Range<usize>, cols: &[u32], v: &[f64], p: &[f64]) -> f64 {
    let (p, c) = (&p[row.clone()], &cols[row]);
    if p.len() == v.len() {
        // Dense rows: the columns are 0..n, so read v directly (vectorizes).
        p.iter().zip(v).map(|(a, b)| a * b).sum()
    } else {
        p.iter().zip(c).map(|(a, &j)| a * v[j as usize]).sum()
    }
}

/// `max ⟨p, v⟩` over `{p ∈ Δ, p ≥ floor, ‖p − p0‖₁ ≤ t}` (CRAAM's greedy with a floor): move
/// up to `t/2` of mass from the lowest-valued entries to the highest. `idx` is the row sorted
/// ascending; writes the row into `out` (indexed like `p0`) and returns the value.
#[allow(clippy::too_many_arguments)]
pub(crate) fn l1_row_max(
    row: std::ops::Range<usize>,
    idx: &[usize],
    cols: &[u32],
    v: &[f64],
    p0: &[f64],
    floor: f64,
    t: f64,
    out: &mut KernelRows<'_>,
) -> f64 {
    let mut value = nominal_row(row, cols, v, p0, out);
    let Some(&top) = idx.last() else { return value };
    let vtop = v[cols[top] as usize];
    let mut budget = 0.5 * t;
    for &k in idx {
        let vk = v[cols[k] as usize];
        if budget <= 0.0 || k == top || vk >= vtop {
            break;
        }
        let take = (p0[k] - floor).max(0.0).min(budget);
        out[k] -= take;
        out[top] += take;
        value += take * (vtop - vk);
        budget -= take;
    }
    value
}

/// What the L1 greedy reads of a row: its lowest-valued entries in ascending order until they
/// hold `mass` above the floor (or the row runs out), then its highest-valued entry. A dense
/// row with the exact state `order` is read off it; others by repeated selection, which for
/// the usual small budgets touches only a few entries instead of sorting the row.
#[allow(clippy::too_many_arguments)]
pub(crate) fn l1_prefix(
    row: std::ops::Range<usize>,
    cols: &[u32],
    n_states: usize,
    v: &[f64],
    p0: &[f64],
    floor: f64,
    mass: f64,
    order: Option<&[u32]>,
    idx: &mut Vec<usize>,
    pairs: &mut Vec<(f64, usize)>,
) {
    idx.clear();
    if row.is_empty() {
        return;
    }
    match order {
        Some(ord) if row.len() == n_states && ord.len() == n_states => {
            let top = row.start + *ord.last().unwrap() as usize;
            let mut acc = 0.0;
            for &c in &ord[..ord.len() - 1] {
                if acc >= mass {
                    break;
                }
                let k = row.start + c as usize;
                idx.push(k);
                acc += (p0[k] - floor).max(0.0);
            }
            idx.push(top);
        }
        _ => {
            pairs.clear();
            pairs.extend(row.map(|k| (v[cols[k] as usize], k)));
            let t = (0..pairs.len())
                .max_by(|&i, &j| pairs[i].0.total_cmp(&pairs[j].0))
                .unwrap();
            let top = pairs.swap_remove(t).1;
            let mut acc = 0.0;
            while acc < mass && !pairs.is_empty() {
                let j = (0..pairs.len())
                    .min_by(|&i, &j| pairs[i].0.total_cmp(&pairs[j].0))
                    .unwrap();
                let k = pairs.swap_remove(j).1;
                idx.push(k);
                acc += (p0[k] - floor).max(0.0);
            }
            idx.push(top);
        }
    }
}

/// The value curve `t ↦ max_{‖p−p0‖₁ ≤ t} ⟨p, v⟩` of an L1 row as (slope, length) pieces with
/// nonincreasing slopes, up to a total length `cap` (or until it is flat). Appends to `segs`.
pub(crate) fn l1_segments(
    idx: &[usize],
    cols: &[u32],
    v: &[f64],
    p0: &[f64],
    floor: f64,
    cap: f64,
    segs: &mut Vec<(f64, f64)>,
) {
    let Some(&top) = idx.last() else { return };
    let vtop = v[cols[top] as usize];
    let mut used = 0.0;
    for &k in idx {
        let vk = v[cols[k] as usize];
        if used >= cap || k == top || vk >= vtop {
            break;
        }
        let len = 2.0 * (p0[k] - floor).max(0.0);
        if len > 0.0 {
            segs.push((0.5 * (vtop - vk), len));
            used += len;
        }
    }
}

/// `max ⟨p, v⟩` over `{p ∈ Δ, p ≥ floor, ‖p − p0‖_∞ ≤ eps}`: start every entry at its lower
/// bound and fill the remaining mass into the highest-valued entries up to their upper bounds.
/// Returns the value and the position (in `idx`, ascending) of the partly filled entry.
pub(crate) fn linf_row_max(
    idx: &[usize],
    cols: &[u32],
    v: &[f64],
    p0: &[f64],
    floor: f64,
    eps: f64,
    out: &mut KernelRows<'_>,
) -> (f64, usize) {
    let mut rest = 1.0;
    for &k in idx {
        out[k] = (p0[k] - eps).max(floor);
        rest -= out[k];
    }
    let mut frac = 0;
    for (pos, &k) in idx.iter().enumerate().rev() {
        let room = (p0[k] + eps).min(1.0) - out[k];
        frac = pos;
        if room >= rest {
            out[k] += rest.max(0.0);
            break;
        }
        out[k] += room;
        rest -= room;
    }
    (
        idx.iter().map(|&k| out[k] * v[cols[k] as usize]).sum(),
        frac,
    )
}

/// The value curve of an L∞ row in its radius as (slope, length) pieces, up to `cap`: an event
/// walk over the radius where an entry reaches the floor or 1, or the partly filled entry
/// changes. Slopes are chords between exact greedy values. `out` is scratch (indexed like `p0`).
#[allow(clippy::too_many_arguments)]
pub(crate) fn linf_segments(
    idx: &[usize],
    cols: &[u32],
    v: &[f64],
    p0: &[f64],
    floor: f64,
    cap: f64,
    out: &mut KernelRows<'_>,
    segs: &mut Vec<(f64, f64)>,
) {
    if idx.len() < 2 {
        return;
    }
    // Beyond this radius no bound moves any more.
    let eps_max = idx
        .iter()
        .map(|&k| (p0[k] - floor).max(1.0 - p0[k]))
        .fold(0.0, f64::max);
    let end = cap.min(eps_max);
    let scale = idx
        .iter()
        .map(|&k| v[cols[k] as usize].abs())
        .fold(0.0, f64::max);
    let (mut eps, mut q) = (0.0, linf_row_max(idx, cols, v, p0, floor, 0.0, out).0);
    let mut guard = 0;
    while eps < end && guard < 8 * idx.len() + 16 {
        guard += 1;
        // The structure just after `eps`.
        let h = 1e-9 * (end - eps).min(1e-3);
        let probe = eps + h;
        let (_, kpos) = linf_row_max(idx, cols, v, p0, floor, probe, out);
        let rate_up = |k: usize| f64::from(p0[k] + probe < 1.0);
        let rate_down = |k: usize| f64::from(p0[k] - probe > floor);
        let mut dp = 0.0;
        for (pos, &k) in idx.iter().enumerate() {
            if pos > kpos {
                dp -= rate_up(k); // filled entries rise with their upper bound
            } else if pos < kpos {
                dp += rate_down(k); // entries at their lower bound release mass
            }
        }
        let kk = idx[kpos];
        let (lo, hi) = ((p0[kk] - probe).max(floor), (p0[kk] + probe).min(1.0));
        let mut next = end;
        if dp > rate_up(kk) {
            next = next.min(probe + (hi - out[kk]) / (dp - rate_up(kk)));
        } else if dp < -rate_down(kk) {
            next = next.min(probe + (out[kk] - lo) / (-rate_down(kk) - dp));
        }
        for &k in idx {
            for e in [p0[k] - floor, 1.0 - p0[k]] {
                if e > probe && e < next {
                    next = e;
                }
            }
        }
        let next = next.max(probe).min(end);
        let qn = linf_row_max(idx, cols, v, p0, floor, next, out).0;
        let slope = (qn - q) / (next - eps);
        if slope <= 1e-15 * scale.max(1e-300) {
            break;
        }
        segs.push((slope, next - eps));
        eps = next;
        q = qn;
    }
}

/// The root `μ` of a nonincreasing piecewise-linear `f(μ) = target`, given every breakpoint
/// (in any order) and that `f` is affine between them: exact up to rounding.
pub(crate) fn pwl_root(f: impl Fn(f64) -> f64, breakpoints: &mut [f64], target: f64) -> f64 {
    breakpoints.sort_unstable_by(f64::total_cmp);
    let n = breakpoints.len();
    if n == 0 {
        return 0.0;
    }
    // Largest breakpoint with f ≥ target (f is nonincreasing).
    let (mut lo, mut hi) = (0usize, n);
    if f(breakpoints[0]) < target {
        // The root lies left of every breakpoint, where `f` is one affine piece.
        let b0 = breakpoints[0];
        let (f0, fl) = (f(b0), f(b0 - 1.0));
        return if f0 == fl {
            b0
        } else {
            b0 - (target - f0) / (fl - f0)
        };
    }
    while hi - lo > 1 {
        let mid = (lo + hi) / 2;
        if f(breakpoints[mid]) >= target {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    let a = breakpoints[lo];
    let fa = f(a);
    if hi == n {
        return a; // f is constant to the right of the last breakpoint
    }
    let b = breakpoints[hi];
    let fb = f(b);
    if fa == fb {
        a
    } else {
        (a + (fa - target) * (b - a) / (fa - fb)).clamp(a, b)
    }
}

/// Euclidean projection of `y` onto `{l ≤ x ≤ u, Σ x = mass}` (needs `Σl ≤ mass ≤ Σu`), exact:
/// `x = clip(y − μ, l, u)` with `μ` the root of a piecewise-linear equation.
pub(crate) fn project_box_simplex(
    y: &[f64],
    l: &[f64],
    u: &[f64],
    mass: f64,
    x: &mut [f64],
    bp: &mut Vec<f64>,
) -> f64 {
    bp.clear();
    for i in 0..y.len() {
        bp.push(y[i] - u[i]);
        bp.push(y[i] - l[i]);
    }
    let f = |mu: f64| -> f64 { (0..y.len()).map(|i| (y[i] - mu).clamp(l[i], u[i])).sum() };
    let mu = pwl_root(f, bp, mass);
    for i in 0..y.len() {
        x[i] = (y[i] - mu).clamp(l[i], u[i]);
    }
    mu
}

/// `argmin ½‖x − y‖² + η‖x − x0‖₁` over `{x ≥ floor, Σ x = 1}`, exact: per entry a soft
/// threshold towards `x0` shifted by the row multiplier `μ`, clipped at the floor. The
/// reference form (sorts `3n` breakpoints); [`L1RowProx`] is the same map for many `η`.
#[cfg(test)]
pub(crate) fn l1_row_prox(
    y: &[f64],
    x0: &[f64],
    floor: f64,
    eta: f64,
    x: &mut [f64],
    bp: &mut Vec<f64>,
) {
    let at = |i: usize, mu: f64| -> f64 {
        let w = y[i] - mu - x0[i];
        let soft = w.signum() * (w.abs() - eta).max(0.0);
        (x0[i] + soft).max(floor)
    };
    bp.clear();
    for i in 0..y.len() {
        bp.push(y[i] - x0[i] - eta);
        bp.push(y[i] - x0[i] + eta);
        bp.push(y[i] + eta - floor);
    }
    let mu = pwl_root(|mu| (0..y.len()).map(|i| at(i, mu)).sum(), bp, 1.0);
    for i in 0..y.len() {
        x[i] = at(i, mu);
    }
}

/// The row prox of [`l1_row_prox`] for one row and many `η`: the entries are sorted once (by
/// `w = y − x0` and by `y`), and each `η` sweeps the `3n` breakpoints of `Σ_i x_i(μ)` in
/// order (`μ = w_i − η`: entry `i` stops rising above `x0_i`; `w_i + η`: starts falling below
/// it; `y_i + η − floor`: reaches the floor), keeping `Σ x = K − cμ` on each piece. `O(n)` per
/// `η` after the `O(n log n)` sorts.
#[derive(Default, Debug)]
pub(crate) struct L1RowProx {
    /// `(w_i, i)` and `(y_i, i)`, sorted; `by_y` filled and sorted only once a sweep reaches a
    /// floor event (until then the least `y`, `y_min`, is all a sweep needs of it).
    by_w: Vec<(f64, u32)>,
    by_y: Vec<(f64, u32)>,
    y_sorted: bool,
    y_min: f64,
    /// Per entry during a sweep: 0 above x0, 1 at x0, 2 below, 3 at the floor; 4 at x0 with
    /// its floor event already passed (rounding can order it first when `x0_i = floor`).
    state: Vec<u8>,
}

/// Rows up to this long may keep their sort order between projections (see
/// [`L1RowProx::prepare`]); the standard library sorts them by stable insertion, so the order
/// is the same either way.
pub(crate) const ORDERED_ROW: usize = 20;

/// What one row prox reports besides the row: `‖x − x0‖₁` and the counts of entries above
/// `x0` and strictly between the floor and `x0` (they give the slope of the budget curve).
#[derive(Clone, Copy, Debug)]
pub(crate) struct RowMove {
    pub dist: f64,
    pub up: usize,
    pub down: usize,
}

impl L1RowProx {
    /// Sorts the row `y` (with nominal `x0`). `order`, when given for a row of at most
    /// [`ORDERED_ROW`] entries, is a permutation of its entries (the order they sorted in last
    /// time): the sort starts from it and writes the new order back. Either way the entries
    /// end sorted by `(w, index)`, so the result does not depend on `order`, only the time.
    pub(crate) fn prepare(&mut self, y: &[f64], x0: &[f64], order: Option<&mut [u8]>) {
        self.by_w.clear();
        match order {
            Some(order) if y.len() <= ORDERED_ROW => {
                debug_assert_eq!(order.len(), y.len());
                self.by_w.extend(order.iter().map(|&i| {
                    let i = i as usize;
                    (y[i] - x0[i], i as u32)
                }));
                // Insertion sort: nearly sorted input costs one comparison per entry.
                let before = |p: &(f64, u32), q: &(f64, u32)| {
                    p.0.total_cmp(&q.0).then(p.1.cmp(&q.1)) == std::cmp::Ordering::Less
                };
                for j in 1..self.by_w.len() {
                    let mut k = j;
                    while k > 0 && before(&self.by_w[k], &self.by_w[k - 1]) {
                        self.by_w.swap(k, k - 1);
                        k -= 1;
                    }
                }
                for (o, p) in order.iter_mut().zip(&self.by_w) {
                    *o = p.1 as u8;
                }
            }
            _ => {
                self.by_w.extend(
                    y.iter()
                        .zip(x0)
                        .enumerate()
                        .map(|(i, (a, b))| (a - b, i as u32)),
                );
                // Rows this short sort by insertion, stably: by `(w, index)` as well.
                self.by_w.sort_unstable_by(|p, q| p.0.total_cmp(&q.0));
            }
        }
        // `by_y` is filled and sorted only if a sweep reaches a floor event.
        self.y_sorted = false;
        self.y_min = y
            .iter()
            .copied()
            .min_by(f64::total_cmp)
            .unwrap_or(f64::INFINITY);
    }

    /// The prox at `η ≥ 0` into `x` (the row last given to [`Self::prepare`]).
    pub(crate) fn apply(
        &mut self,
        y: &[f64],
        x0: &[f64],
        floor: f64,
        eta: f64,
        x: &mut [f64],
    ) -> RowMove {
        let n = y.len();
        self.state.clear();
        self.state.resize(n, 0);
        // μ → −∞: every entry above x0, Σ x = Σ (y_i − η) − nμ.
        let mut k: f64 = y.iter().map(|v| v - eta).sum();
        let mut c = n;
        let (mut a, mut b, mut f) = (0, 0, 0);
        let mut mu = f64::NAN;
        let mut last = f64::NEG_INFINITY;
        let next = |v: &[(f64, u32)], j: usize, shift: f64| {
            v.get(j).map_or(f64::INFINITY, |p| p.0 + shift)
        };
        // The head of each of the three sorted event streams (ties: taken in this order).
        let (rise, fall, to_floor) = (-eta, eta, eta - floor);
        let mut ea = next(&self.by_w, 0, rise);
        let mut eb = next(&self.by_w, 0, fall);
        let mut ef = if self.y_sorted {
            next(&self.by_y, 0, to_floor)
        } else if n > 0 {
            self.y_min + to_floor
        } else {
            f64::INFINITY
        };
        loop {
            let at = ea.min(eb).min(ef);
            if at == f64::INFINITY {
                break;
            }
            if k - c as f64 * at <= 1.0 {
                // The root lies on the piece that ends here.
                mu = if c > 0 { (k - 1.0) / c as f64 } else { last };
                break;
            }
            last = at;
            if ea == at {
                let i = self.by_w[a].1 as usize;
                k += x0[i] - (y[i] - eta);
                c -= 1;
                self.state[i] = 1;
                a += 1;
                ea = next(&self.by_w, a, rise);
            } else if eb == at {
                let i = self.by_w[b].1 as usize;
                if self.state[i] == 4 {
                    // x0_i = floor: straight from x0 to the floor.
                    k += floor - x0[i];
                    self.state[i] = 3;
                } else {
                    k += (y[i] + eta) - x0[i];
                    c += 1;
                    self.state[i] = 2;
                }
                b += 1;
                eb = next(&self.by_w, b, fall);
            } else {
                if !self.y_sorted {
                    // The first floor event: the order by `y` is needed from here on.
                    self.by_y.clear();
                    self.by_y
                        .extend(y.iter().enumerate().map(|(i, &v)| (v, i as u32)));
                    self.by_y.sort_unstable_by(|p, q| p.0.total_cmp(&q.0));
                    self.y_sorted = true;
                }
                let i = self.by_y[f].1 as usize;
                if self.state[i] == 2 {
                    k += floor - (y[i] + eta);
                    c -= 1;
                    self.state[i] = 3;
                } else {
                    self.state[i] = 4;
                }
                f += 1;
                ef = next(&self.by_y, f, to_floor);
            }
        }
        if mu.is_nan() {
            mu = last;
        }
        let mut m = RowMove {
            dist: 0.0,
            up: 0,
            down: 0,
        };
        for i in 0..n {
            // The soft threshold `x0 + sign(w) max(|w| − η, 0)`, clipped at the floor, written
            // with comparisons (the same value, bit for bit; `w` is never NaN here).
            let w = y[i] - mu - x0[i];
            let t = w.abs() - eta;
            let v = if t > 0.0 {
                if w > 0.0 {
                    x0[i] + t
                } else {
                    x0[i] - t
                }
            } else {
                x0[i]
            };
            let v = if v > floor { v } else { floor };
            x[i] = v;
            if v > x0[i] {
                m.up += 1;
            } else if v < x0[i] && v > floor {
                m.down += 1;
            }
            m.dist += (v - x0[i]).abs();
        }
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::generators::uniform;
    use rand::SeedableRng;

    /// The sweep gives the reference (sort every breakpoint, bisect) row prox, on rows with
    /// floors, entries at the floor, ties and `η` from 0 to beyond the spread.
    #[test]
    fn sweep_row_prox_matches_the_reference() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut bp = Vec::new();
        let mut prox = L1RowProx::default();
        for case in 0..3000 {
            let n = 1 + case % 12;
            let floor = [0.0, 0.01, 1.0 / (n as f64 + 1.0)][case % 3].min(1.0 / n as f64);
            let mut x0: Vec<f64> = (0..n).map(|_| uniform(&mut rng)).collect();
            if case % 5 == 0 && n > 1 {
                x0[0] = 0.0; // an entry at the floor
            }
            let total: f64 = x0.iter().sum();
            let spare = 1.0 - floor * n as f64;
            x0.iter_mut().for_each(|v| *v = floor + spare * *v / total);
            let y: Vec<f64> = x0
                .iter()
                .map(|v| {
                    if case % 7 == 0 {
                        v + 0.25 // ties: one shift for every entry
                    } else {
                        v + 0.5 * (uniform(&mut rng) - 0.5)
                    }
                })
                .collect();
            let eta = [0.0, 1e-3, 0.05, 0.3, 2.0][case % 5];
            let (mut a, mut b) = (vec![0.0; n], vec![0.0; n]);
            l1_row_prox(&y, &x0, floor, eta, &mut a, &mut bp);
            prox.prepare(&y, &x0, None);
            // Another η first: the sweep keeps what it sorted lazily between calls.
            let (mut c, mut d) = (vec![0.0; n], vec![0.0; n]);
            let other = [0.5, 0.0, 2.0, 1e-4, 0.05][case % 5];
            prox.apply(&y, &x0, floor, other, &mut c);
            l1_row_prox(&y, &x0, floor, other, &mut d, &mut bp);
            assert!(c.iter().zip(&d).all(|(p, q)| (p - q).abs() <= 1e-12));
            let m = prox.apply(&y, &x0, floor, eta, &mut b);
            let dist: f64 = b.iter().zip(&x0).map(|(p, q)| (p - q).abs()).sum();
            assert_eq!(m.dist, dist, "case {case}");
            let up = b.iter().zip(&x0).filter(|(p, q)| p > q).count();
            let down = b
                .iter()
                .zip(&x0)
                .filter(|(p, q)| p < q && **p > floor)
                .count();
            assert_eq!((m.up, m.down), (up, down), "case {case}");
            for i in 0..n {
                assert!(
                    (a[i] - b[i]).abs() <= 1e-12,
                    "case {case}: entry {i}: {} vs {}",
                    a[i],
                    b[i]
                );
                assert!(b[i] >= floor);
            }
            assert!((b.iter().sum::<f64>() - 1.0).abs() <= 1e-12, "case {case}");
        }
    }
}
