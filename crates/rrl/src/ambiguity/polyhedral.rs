//! The polyhedral sets of SPEC §3: `sa-rect-l1`, `s-rect-l1`, `sa-rect-linf`, `s-rect-linf`.
//!
//! Worst cases: CRAAM's greedy for an L1 row, a box greedy for an L∞ row, and for the
//! s-rectangular sets the budget allocation / level homotopy of `srect` over the rows'
//! piecewise-linear value curves. Projections: exact, by a multiplier search on the norm budget
//! with exact per-row subproblems (soft thresholds, box-constrained simplices).

use super::rows::{
    dot_row, l1_prefix, l1_row_max, l1_segments, linf_row_max, linf_segments, nominal_row,
    project_box_simplex, sorted_row, L1RowProx, ORDERED_ROW,
};
use super::srect::{self, Curves};
use super::{
    check_floor, nominal_on_support, resolve_radius, AmbiguityError, AmbiguitySet, Objective,
    OracleScratch, Radius, RectangularSet, Rectangularity, Support,
};
use crate::ambiguity::KernelRows;
use crate::model::Kernel;

/// Which norm measures the distance of a row to its nominal row.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Norm {
    /// The L1 norm.
    L1,
    /// The L∞ norm.
    Linf,
}

/// `{ξ : rows in the simplex, ξ ≥ floor, N(ξ_B − ξ⁰_B) ≤ κ_B}` where a block `B` is a row
/// (sa-rectangular) or a state with `N = Σ_a ‖·‖` over its rows (s-rectangular).
#[derive(Clone, Debug)]
pub struct PolyhedralBall {
    name: &'static str,
    norm: Norm,
    by_state: bool,
    nominal: Kernel,
    radius: Vec<f64>,
    floor: f64,
    /// Each short row's entry order at its last L1 projection (see [`SortOrders`]).
    orders: SortOrders,
}

/// Per kernel entry, the position-to-entry order its row sorted in at the last L1 projection,
/// for rows of at most [`ORDERED_ROW`] entries (Algorithm 1 projects nearly the same point
/// again and again, so the next sort starts nearly sorted), in chunks of [`ORDER_CHUNK`]
/// states with a lock each (projections of different states may run at once). Allocated at
/// the first projection; a clone starts empty. Only a cache: the projection is the same
/// without it.
#[derive(Debug, Default)]
struct SortOrders(std::sync::OnceLock<Vec<std::sync::Mutex<Vec<u8>>>>);

/// States per lock of [`SortOrders`].
const ORDER_CHUNK: usize = 16;

impl SortOrders {
    /// The chunks, each starting as the identity order of its rows.
    fn get(&self, p: &crate::model::Pattern) -> &[std::sync::Mutex<Vec<u8>>] {
        self.0.get_or_init(|| {
            let (ns, na, ptr) = (p.n_states(), p.n_actions(), p.row_ptr());
            (0..ns.div_ceil(ORDER_CHUNK))
                .map(|c| {
                    let (r0, r1) = (c * ORDER_CHUNK * na, ((c + 1) * ORDER_CHUNK).min(ns) * na);
                    let mut o = vec![0u8; ptr[r1] - ptr[r0]];
                    for r in r0..r1 {
                        let row = &mut o[ptr[r] - ptr[r0]..ptr[r + 1] - ptr[r0]];
                        if row.len() <= ORDERED_ROW {
                            row.iter_mut().enumerate().for_each(|(j, v)| *v = j as u8);
                        }
                    }
                    std::sync::Mutex::new(o)
                })
                .collect()
        })
    }
}

impl Clone for SortOrders {
    fn clone(&self) -> Self {
        SortOrders::default()
    }
}

impl PolyhedralBall {
    /// `sa-rect-l1`: `‖ξ(s,a,·) − ξ⁰(s,a,·)‖₁ ≤ t_{s,a}`.
    pub fn sa_rect_l1(
        nominal: &Kernel,
        radius: &Radius,
        support: Support,
        floor: f64,
    ) -> Result<Self, AmbiguityError> {
        Self::build(
            "sa-rect-l1",
            Norm::L1,
            false,
            nominal,
            radius,
            support,
            floor,
        )
    }
    /// `s-rect-l1`: `Σ_a ‖ξ(s,a,·) − ξ⁰(s,a,·)‖₁ ≤ κ_s`.
    pub fn s_rect_l1(
        nominal: &Kernel,
        radius: &Radius,
        support: Support,
        floor: f64,
    ) -> Result<Self, AmbiguityError> {
        Self::build("s-rect-l1", Norm::L1, true, nominal, radius, support, floor)
    }
    /// `sa-rect-linf`: `‖ξ(s,a,·) − ξ⁰(s,a,·)‖_∞ ≤ t_{s,a}`.
    pub fn sa_rect_linf(
        nominal: &Kernel,
        radius: &Radius,
        support: Support,
        floor: f64,
    ) -> Result<Self, AmbiguityError> {
        Self::build(
            "sa-rect-linf",
            Norm::Linf,
            false,
            nominal,
            radius,
            support,
            floor,
        )
    }
    /// `s-rect-linf`: `Σ_a ‖ξ(s,a,·) − ξ⁰(s,a,·)‖_∞ ≤ κ_s`.
    pub fn s_rect_linf(
        nominal: &Kernel,
        radius: &Radius,
        support: Support,
        floor: f64,
    ) -> Result<Self, AmbiguityError> {
        Self::build(
            "s-rect-linf",
            Norm::Linf,
            true,
            nominal,
            radius,
            support,
            floor,
        )
    }

    fn build(
        name: &'static str,
        norm: Norm,
        by_state: bool,
        nominal: &Kernel,
        radius: &Radius,
        support: Support,
        floor: f64,
    ) -> Result<Self, AmbiguityError> {
        let nominal = nominal_on_support(nominal, support)?;
        check_floor(name, &nominal, floor)?;
        let p = nominal.pattern();
        let (ns, na) = (p.n_states(), p.n_actions());
        let (blocks, per) = if by_state {
            (ns, "state")
        } else {
            (ns * na, "state-action pair")
        };
        let radius = resolve_radius(name, radius, blocks, per, na)?;
        Ok(PolyhedralBall {
            name,
            norm,
            by_state,
            nominal,
            radius,
            floor,
            orders: SortOrders::default(),
        })
    }

    /// The radius of state `s` (s-rect) or of row `(s, a)` (sa-rect).
    pub fn radius(&self, s: usize, a: usize) -> f64 {
        if self.by_state {
            self.radius[s]
        } else {
            self.radius[s * self.nominal.pattern().n_actions() + a]
        }
    }

    fn row_dist(&self, x: &[f64], x0: &[f64]) -> f64 {
        let d = x.iter().zip(x0).map(|(a, b)| (a - b).abs());
        match self.norm {
            Norm::L1 => d.sum(),
            Norm::Linf => d.fold(0.0, f64::max),
        }
    }

    /// Writes the worst row `(s, a)` for radius `eps` into `xi`; returns `⟨ξ(s,a,·), v⟩`.
    fn row_at(
        &self,
        s: usize,
        a: usize,
        eps: f64,
        obj: Objective<'_>,
        xi: &mut KernelRows<'_>,
        sc: &mut OracleScratch,
    ) -> f64 {
        let p = self.nominal.pattern();
        let (r, cols, p0) = (p.row(s, a), obj.cols(p), self.nominal.values());
        match self.norm {
            Norm::L1 => {
                let mass = 0.5 * eps;
                let (ns, floor) = (p.n_states(), self.floor);
                let (idx, pairs) = (&mut sc.idx, &mut sc.pairs);
                l1_prefix(
                    r.clone(),
                    cols,
                    ns,
                    obj.v,
                    p0,
                    floor,
                    mass,
                    obj.order,
                    idx,
                    pairs,
                );
                l1_row_max(r, &sc.idx, cols, obj.v, p0, self.floor, eps, xi)
            }
            Norm::Linf => {
                sorted_row(r, cols, p.n_states(), obj.v, obj.order, &mut sc.idx);
                linf_row_max(&sc.idx, cols, obj.v, p0, self.floor, eps, xi).0
            }
        }
    }

    /// [`Self::row_at`], or the nominal row (value from `sc.f`) when the row gets no budget.
    fn row_or_nominal(
        &self,
        s: usize,
        a: usize,
        eps: f64,
        obj: Objective<'_>,
        xi: &mut KernelRows<'_>,
        sc: &mut OracleScratch,
    ) -> f64 {
        if eps > 0.0 {
            self.row_at(s, a, eps, obj, xi, sc)
        } else {
            let p = self.nominal.pattern();
            nominal_row(p.row(s, a), obj.cols(p), obj.v, self.nominal.values(), xi);
            sc.f[a]
        }
    }

    /// The value curves of every row of state `s` into the scratch (pieces up to `κ_s`), and
    /// the nominal values `⟨ξ⁰(s,a,·), v⟩` into `sc.f`.
    fn curves(&self, s: usize, obj: Objective<'_>, sc: &mut OracleScratch) {
        let p = self.nominal.pattern();
        let (na, cols, p0) = (p.n_actions(), obj.cols(p), self.nominal.values());
        let cap = self.radius[s];
        sc.segs.clear();
        sc.seg_ptr.clear();
        sc.seg_ptr.push(0);
        sc.f.clear();
        for a in 0..na {
            let r = p.row(s, a);
            sc.f.push(dot_row(r.clone(), cols, obj.v, p0));
            match self.norm {
                Norm::L1 => {
                    let (ns, floor) = (p.n_states(), self.floor);
                    let (idx, pairs) = (&mut sc.idx, &mut sc.pairs);
                    l1_prefix(
                        r,
                        cols,
                        ns,
                        obj.v,
                        p0,
                        floor,
                        0.5 * cap,
                        obj.order,
                        idx,
                        pairs,
                    );
                    l1_segments(&sc.idx, cols, obj.v, p0, self.floor, cap, &mut sc.segs)
                }
                Norm::Linf => {
                    sorted_row(r.clone(), cols, p.n_states(), obj.v, obj.order, &mut sc.idx);
                    // Scratch for the row, at its kernel positions.
                    sc.row.resize(r.len().max(sc.row.len()), 0.0);
                    linf_segments(
                        &sc.idx,
                        cols,
                        obj.v,
                        p0,
                        self.floor,
                        cap,
                        &mut KernelRows::window(r.start, &mut sc.row[..r.len()]),
                        &mut sc.segs,
                    )
                }
            }
            sc.seg_ptr.push(sc.segs.len());
        }
    }

    /// Projection of one block (rows `rows`, each a range of entries) with budget `kappa`.
    fn project_block(
        &self,
        xi: &mut KernelRows<'_>,
        rows: &[std::ops::Range<usize>],
        kappa: f64,
        sc: &mut OracleScratch,
        mut orders: Option<(usize, &mut [u8])>,
    ) {
        let x0 = self.nominal.values();
        let floor = self.floor;
        let width = rows.iter().map(|r| r.len()).max().unwrap_or(0);
        sc.f.resize(width, 0.0);
        sc.g.resize(width, 0.0);
        sc.h.resize(width, 0.0);
        sc.y.clear();
        for r in rows {
            sc.y.extend_from_slice(&xi[r.clone()]);
        }
        let OracleScratch {
            y, f, g, h, bp, l1, ..
        } = sc;
        let offsets: Vec<usize> = rows
            .iter()
            .scan(0, |o, r| {
                let start = *o;
                *o += r.len();
                Some(start)
            })
            .collect();
        match self.norm {
            Norm::Linf if rows.len() == 1 => {
                let r = rows[0].clone();
                let n = r.len();
                for (i, k) in r.clone().enumerate() {
                    f[i] = (x0[k] - kappa).max(floor);
                    g[i] = (x0[k] + kappa).min(1.0);
                }
                project_box_simplex(&y[..n], &f[..n], &g[..n], 1.0, &mut xi[r], bp);
            }
            Norm::L1 => {
                // dist(η) = Σ_rows ‖prox_η(y) − x0‖₁ is nonincreasing and piecewise linear in
                // η; on a piece its slope is Σ_rows −4|U||D|/(|U|+|D|) (U, D: the entries above
                // and strictly between the floor and below x0), so a safeguarded Newton search
                // lands on dist = κ in a few evaluations.
                if l1.len() < rows.len() {
                    l1.resize_with(rows.len(), L1RowProx::default);
                }
                for ((r, &o), p) in rows.iter().zip(&offsets).zip(l1.iter_mut()) {
                    let order = orders
                        .as_mut()
                        .map(|(base, ord)| &mut ord[r.start - *base..r.end - *base]);
                    p.prepare(&y[o..o + r.len()], &x0[r.clone()], order);
                }
                let mut dist_at = |eta: f64, xi: &mut KernelRows<'_>| -> (f64, f64) {
                    let (mut d, mut slope) = (0.0, 0.0);
                    for ((r, &o), p) in rows.iter().zip(&offsets).zip(l1.iter_mut()) {
                        let n = r.len();
                        let m =
                            p.apply(&y[o..o + n], &x0[r.clone()], floor, eta, &mut xi[r.clone()]);
                        d += m.dist;
                        if m.up + m.down > 0 {
                            slope -= 4.0 * (m.up * m.down) as f64 / (m.up + m.down) as f64;
                        }
                    }
                    (d, slope)
                };
                let at_zero = dist_at(0.0, xi);
                if at_zero.0 <= kappa {
                    return;
                }
                let mut hi = 0.0f64;
                for (r, &o) in rows.iter().zip(&offsets) {
                    let diff = (0..r.len()).map(|i| y[o + i] - x0[r.start + i]);
                    let (mn, mx) = diff.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), d| {
                        (a.min(d), b.max(d))
                    });
                    hi = hi.max(0.5 * (mx - mn) + 1e-300);
                }
                let (eta, written) = newton_decreasing(|e| dist_at(e, xi), 0.0, at_zero, hi, kappa);
                if !written {
                    dist_at(eta, xi);
                }
            }
            Norm::Linf => {
                // Σ_a ε_a(η) = κ where ε_a(η) makes the row's marginal gain −D_a'(ε) equal η.
                // On a piece where each entry's place (at its moving upper or lower bound, at
                // a fixed cap, or free) is fixed, the row's projection is affine in ε and its
                // gain linear, with slope −((|U| − |L|)²/|F| + |U| + |L|); the gain is convex
                // (entries only leave the bounds as ε grows), so ε_a(η) and Σ_a ε_a(η) are
                // convex and piecewise linear too, and safeguarded Newton searches on the exact
                // slopes land on both roots in a few steps.
                let eps_max = |r: &std::ops::Range<usize>| {
                    r.clone()
                        .map(|k| (x0[k] - floor).max(1.0 - x0[k]))
                        .fold(0.0, f64::max)
                };
                // The row's gain at radius ε and the slope of its piece to the right of ε.
                let mut gain = |r: &std::ops::Range<usize>,
                                o: usize,
                                eps: f64,
                                out: &mut KernelRows<'_>|
                 -> (f64, f64) {
                    let n = r.len();
                    for (i, k) in r.clone().enumerate() {
                        f[i] = (x0[k] - eps).max(floor);
                        g[i] = (x0[k] + eps).min(1.0);
                    }
                    let mu =
                        project_box_simplex(&y[o..o + n], &f[..n], &g[..n], 1.0, &mut h[..n], bp);
                    out[r.clone()].copy_from_slice(&h[..n]);
                    let mut gsum = 0.0;
                    let (mut up, mut down, mut free) = (0usize, 0usize, 0usize);
                    for (i, k) in r.clone().enumerate() {
                        let v = y[o + i] - mu;
                        let (up_moves, down_moves) = (x0[k] + eps < 1.0, x0[k] - eps > floor);
                        if h[i] == g[i] && v > h[i] && up_moves {
                            gsum += v - h[i];
                            up += 1;
                        } else if h[i] == f[i] && v < h[i] && down_moves {
                            gsum += h[i] - v;
                            down += 1;
                        } else if !((h[i] == g[i] && v >= h[i]) || (h[i] == f[i] && v <= h[i]))
                            || (h[i] == g[i] && up_moves)
                            || (h[i] == f[i] && down_moves)
                        {
                            // Strictly inside, or on a moving bound it leaves as ε grows.
                            free += 1;
                        }
                    }
                    let (u, d) = (up as f64, down as f64);
                    let slope = if free > 0 {
                        -((u - d) * (u - d) / free as f64 + u + d)
                    } else {
                        -(u + d)
                    };
                    (gsum, slope)
                };
                // Each row's gain at its largest and smallest radius: they do not depend on η.
                let tops: Vec<f64> = rows.iter().map(eps_max).collect();
                let at_top: Vec<f64> = (rows.iter().zip(&offsets).zip(&tops))
                    .map(|((r, &o), &t)| gain(r, o, t, xi).0)
                    .collect();
                let at_zero: Vec<(f64, f64)> = (rows.iter().zip(&offsets))
                    .map(|(r, &o)| gain(r, o, EPS0, xi))
                    .collect();
                let hi = at_zero.iter().fold(0.0f64, |a, b| a.max(b.0));
                // Σ_a ε_a(η), each row written at its ε_a, and the slope to the right in η.
                let mut spend = |eta: f64, xi: &mut KernelRows<'_>| -> (f64, f64) {
                    let (mut total, mut slope) = (0.0, 0.0);
                    for (i, (r, &o)) in rows.iter().zip(&offsets).enumerate() {
                        let top = tops[i];
                        let e = if at_top[i] > eta {
                            top
                        } else if at_zero[i].0 <= eta {
                            0.0
                        } else {
                            let tol = 1e-14 * at_zero[i].0.abs().max(eta.abs()).max(1e-300);
                            newton_decreasing_tol(
                                |e| gain(r, o, e, xi),
                                EPS0,
                                at_zero[i],
                                top,
                                eta,
                                tol,
                            )
                            .0
                        };
                        let (_, s) = gain(r, o, e, xi);
                        if e > 0.0 && e < top && s < 0.0 {
                            slope += 1.0 / s;
                        }
                        total += e;
                    }
                    (total, slope)
                };
                let at_lo = spend(0.0, xi);
                if at_lo.0 <= kappa {
                    return;
                }
                let top = hi * 1.0001 + 1e-300;
                let (eta, written) = newton_decreasing(|e| spend(e, xi), 0.0, at_lo, top, kappa);
                if !written {
                    spend(eta, xi);
                }
            }
        }
    }
}

/// Kernels with at least this many entries are projected in parallel, in chunks of
/// `PROJECTION_CHUNK` states.
const PARALLEL_PROJECTION_ENTRIES: usize = 20_000;
const PROJECTION_CHUNK: usize = 64;

/// The radius standing in for `0⁺` where a row's marginal gain is read: at exactly 0 the box
/// pins every entry and the simplex multiplier is not determined.
const EPS0: f64 = 1e-14;

/// For a nonincreasing piecewise-linear `f` on `[lo, hi]` with `f(lo) > target ≥ f(hi)`, a
/// point with `f = target` (up to rounding). `f` returns its value and the slope of the piece
/// to the right of the point. Newton steps go from the bracket's left end (for a convex `f`,
/// like the L1 budget curves, they stay left of the root and reach it piece by piece; on the
/// piece that holds the root one step is exact), with a bisection whenever three steps have
/// not halved the bracket. `at_lo` is `f(lo)`, which the caller has already computed.
/// Returns a point with `f ≤ target` (up to rounding), and whether it was the last point `f`
/// saw.
fn newton_decreasing(
    f: impl FnMut(f64) -> (f64, f64),
    lo: f64,
    at_lo: (f64, f64),
    hi: f64,
    target: f64,
) -> (f64, bool) {
    let tol = 1e-14 * target.abs().max(1e-300);
    newton_decreasing_tol(f, lo, at_lo, hi, target, tol)
}

/// [`newton_decreasing`], done once `|f − target| ≤ tol`.
fn newton_decreasing_tol(
    mut f: impl FnMut(f64) -> (f64, f64),
    lo: f64,
    at_lo: (f64, f64),
    hi: f64,
    target: f64,
    tol: f64,
) -> (f64, bool) {
    let (mut lo, mut hi) = (lo, hi);
    let (mut f_lo, mut s_lo) = at_lo;
    let (mut width, mut since) = (hi - lo, 0);
    for _ in 0..200 {
        if hi - lo <= 2.0 * f64::EPSILON * hi.abs().max(1e-300) {
            break;
        }
        let newton = if s_lo < 0.0 {
            lo + (f_lo - target) / -s_lo
        } else {
            f64::NAN
        };
        let t = if since < 3 && newton > lo && newton < hi {
            since += 1;
            newton
        } else {
            since = 0;
            0.5 * (lo + hi)
        };
        let (ft, st) = f(t);
        if (ft - target).abs() <= tol {
            return (t, true);
        }
        if ft > target {
            (lo, f_lo, s_lo) = (t, ft, st);
        } else {
            hi = t;
        }
        if hi - lo <= 0.5 * width {
            (width, since) = (hi - lo, 0);
        }
    }
    (hi, false)
}

impl AmbiguitySet for PolyhedralBall {
    fn name(&self) -> &'static str {
        self.name
    }
    fn nominal(&self) -> &Kernel {
        &self.nominal
    }
    fn project(&self, xi: &mut [f64]) {
        let ns = self.nominal.pattern().n_states();
        self.project_states(0..ns, &mut KernelRows::whole(xi));
    }

    fn project_states(&self, states: std::ops::Range<usize>, xi: &mut KernelRows<'_>) -> bool {
        use rayon::prelude::*;
        let p = self.nominal.pattern();
        // States in chunks of whole rows; chunks are independent, so the result does not
        // depend on how many threads run them. Small kernels stay on this thread.
        let (ns, na) = (p.n_states(), p.n_actions());
        debug_assert!(states.end <= ns);
        let chunk = if p.nnz() >= PARALLEL_PROJECTION_ENTRIES {
            PROJECTION_CHUNK
        } else {
            ns.max(1)
        };
        let ptr = p.row_ptr();
        let (r0, r1) = (states.start * na, states.end * na);
        debug_assert_eq!(xi.base(), ptr[r0]);
        let orders = match self.norm {
            Norm::L1 => Some(self.orders.get(p)),
            Norm::Linf => None,
        };
        let pieces: Vec<_> = crate::model::row_pieces(xi.values(), &ptr[r0..], r1 - r0, chunk * na)
            .into_iter()
            .map(|(a, b, xi)| {
                let (a, b) = (r0 + a, r0 + b);
                (a / na..b / na, KernelRows::window(ptr[a], xi))
            })
            .collect();
        let run = |(states, mut xi): (std::ops::Range<usize>, KernelRows<'_>)| {
            let mut sc = OracleScratch::default();
            let mut rows = Vec::with_capacity(na);
            // The sort orders of the states' chunk, when no other projection holds them (one
            // running beside this one on the same states goes without: the same result).
            let mut held: Option<(usize, std::sync::MutexGuard<'_, Vec<u8>>)> = None;
            for s in states {
                let c = s / ORDER_CHUNK;
                if held.as_ref().map(|h| h.0) != Some(c) {
                    held = orders.and_then(|o| o[c].try_lock().ok()).map(|g| (c, g));
                }
                let base = ptr[(s / ORDER_CHUNK) * ORDER_CHUNK * na];
                if self.by_state {
                    rows.clear();
                    rows.extend((0..na).map(|a| p.row(s, a)));
                    let ord = held.as_mut().map(|(_, o)| (base, &mut o[..]));
                    self.project_block(&mut xi, &rows, self.radius[s], &mut sc, ord);
                } else {
                    for a in 0..na {
                        let r = [p.row(s, a)];
                        let ord = held.as_mut().map(|(_, o)| (base, &mut o[..]));
                        self.project_block(&mut xi, &r, self.radius(s, a), &mut sc, ord);
                    }
                }
            }
        };
        if pieces.len() > 1 {
            pieces.into_par_iter().for_each(run);
        } else {
            pieces.into_iter().for_each(run);
        }
        true
    }

    fn contains(&self, xi: &[f64], tol: f64) -> bool {
        let p = self.nominal.pattern();
        let x0 = self.nominal.values();
        (0..p.n_states()).all(|s| {
            let mut total = 0.0;
            for a in 0..p.n_actions() {
                let r = p.row(s, a);
                let row = &xi[r.clone()];
                if (row.iter().sum::<f64>() - 1.0).abs() > tol
                    || row.iter().any(|&v| v < self.floor - tol)
                {
                    return false;
                }
                let d = self.row_dist(row, &x0[r]);
                if !self.by_state && d > self.radius(s, a) + tol {
                    return false;
                }
                total += d;
            }
            !self.by_state || total <= self.radius[s] + tol
        })
    }
}

impl RectangularSet for PolyhedralBall {
    fn rectangularity(&self) -> Rectangularity {
        if self.by_state {
            Rectangularity::State
        } else {
            Rectangularity::StateAction
        }
    }

    fn row_worst(
        &self,
        s: usize,
        a: usize,
        obj: Objective<'_>,
        xi: &mut KernelRows<'_>,
        sc: &mut OracleScratch,
    ) -> f64 {
        self.row_at(s, a, self.radius(s, a), obj, xi, sc)
    }

    fn worst_case(
        &self,
        s: usize,
        w: &[f64],
        obj: Objective<'_>,
        xi: &mut KernelRows<'_>,
        sc: &mut OracleScratch,
    ) -> f64 {
        if !self.by_state {
            return super::sa_worst_case(self, s, w, obj, xi, sc);
        }
        let na = self.nominal.pattern().n_actions();
        self.curves(s, obj, sc);
        let mut eps = std::mem::take(&mut sc.eps);
        eps.resize(na, 0.0);
        srect::allocate(
            w,
            &Curves {
                segs: &sc.segs,
                ptr: &sc.seg_ptr,
            },
            self.radius[s],
            &mut eps,
        );
        let mut value = 0.0;
        for a in 0..na {
            let q = self.row_or_nominal(s, a, eps[a], obj, xi, sc);
            value += w[a] * q;
        }
        sc.eps = eps;
        value
    }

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
        if !self.by_state {
            return super::sa_robust_choice(self, s, cost, gamma, obj, pi, xi, sc);
        }
        let na = self.nominal.pattern().n_actions();
        self.curves(s, obj, sc);
        let base: Vec<f64> = (0..na).map(|a| cost[a] + gamma * sc.f[a]).collect();
        let mut eps = std::mem::take(&mut sc.eps);
        eps.resize(na, 0.0);
        srect::robust_choice(
            &base,
            gamma,
            &Curves {
                segs: &sc.segs,
                ptr: &sc.seg_ptr,
            },
            self.radius[s],
            &mut eps,
            pi,
        );
        let mut value = 0.0;
        for a in 0..na {
            let q = self.row_or_nominal(s, a, eps[a], obj, xi, sc);
            value += pi[a] * (cost[a] + gamma * q);
        }
        sc.eps = eps;
        value
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ambiguity::Support;
    use crate::model::generators::{garnet, uniform};
    use rand::SeedableRng;

    /// The kept sort orders change the time of an L1 projection, never its result: a set
    /// projecting point after point (its orders warm) gives, bit for bit, what a fresh copy
    /// gives and what it gives without its orders (held elsewhere), for rows of 1 to 12 and of
    /// 30 entries (past [`ORDERED_ROW`]), with ties (entries at their nominal value) and floors.
    #[test]
    fn kept_sort_orders_do_not_change_l1_projections() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        for (case, branching) in [1, 2, 5, 12, 30].into_iter().enumerate() {
            let mdp = garnet(40, 3, branching, 0.9, case as u64);
            let least = mdp.kernel().values().iter().copied().fold(1.0, f64::min);
            let floor = if case % 2 == 0 { 0.0 } else { 0.5 * least };
            let radius = Radius::Scalar(0.3);
            let sets = [
                PolyhedralBall::s_rect_l1(mdp.kernel(), &radius, Support::Nominal, floor),
                PolyhedralBall::sa_rect_l1(mdp.kernel(), &radius, Support::Nominal, floor),
            ];
            for set in sets {
                let set = set.expect("a set");
                let x0 = set.nominal().values().to_vec();
                let mut xi = x0.clone();
                for step in 0..60 {
                    let y: Vec<f64> = xi
                        .iter()
                        .zip(&x0)
                        .map(|(x, c)| match (step + (c * 1e6) as usize) % 4 {
                            0 => *c,
                            _ => x + 0.2 * (uniform(&mut rng) - 0.5),
                        })
                        .collect();
                    let (mut warm, mut fresh, mut without) = (y.clone(), y.clone(), y.clone());
                    set.project(&mut warm);
                    set.clone().project(&mut fresh);
                    {
                        let chunks = set.orders.get(set.nominal.pattern());
                        let _held: Vec<_> = chunks.iter().map(|c| c.lock().unwrap()).collect();
                        set.project(&mut without);
                    }
                    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                    assert_eq!(bits(&warm), bits(&fresh), "{} step {step}", set.name);
                    assert_eq!(bits(&warm), bits(&without), "{} step {step}", set.name);
                    assert!(set.contains(&warm, 1e-9), "{} step {step}", set.name);
                    xi = warm;
                }
            }
        }
    }
}
