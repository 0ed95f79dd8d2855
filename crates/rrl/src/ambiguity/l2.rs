//! Euclidean balls intersected with the kernel simplices: `sa-rect-l2` (one ball per row) and
//! `s-rect-l2` (one Frobenius ball per state, the paper's experiment).

use super::{
    check_floor, nominal_on_support, resolve_radius, simplex, AmbiguityError, AmbiguitySet,
    Objective, OracleScratch, Radius, RectangularSet, Rectangularity, Support,
};
use crate::ambiguity::KernelRows;
use crate::model::Kernel;

/// `{ξ : rows in the simplex, ξ ≥ floor, ‖ξ_B − ξ⁰_B‖₂ ≤ κ_B}` for blocks `B` that are rows
/// (`sa-rect-l2`) or states (`s-rect-l2`).
#[derive(Clone, Debug)]
pub struct L2Ball {
    name: &'static str,
    by_state: bool,
    nominal: Kernel,
    /// Entry ranges of each block, and of the rows inside it.
    blocks: Vec<(std::ops::Range<usize>, Vec<std::ops::Range<usize>>)>,
    radius: Vec<f64>,
    floor: f64,
}

impl L2Ball {
    /// `s-rect-l2`: `‖ξ(s,·,·) − ξ⁰(s,·,·)‖_F ≤ κ_s`.
    pub fn s_rect(
        nominal: &Kernel,
        radius: &Radius,
        support: Support,
        floor: f64,
    ) -> Result<Self, AmbiguityError> {
        Self::build("s-rect-l2", true, nominal, radius, support, floor)
    }
    /// `sa-rect-l2`: `‖ξ(s,a,·) − ξ⁰(s,a,·)‖₂ ≤ t_{s,a}`.
    pub fn sa_rect(
        nominal: &Kernel,
        radius: &Radius,
        support: Support,
        floor: f64,
    ) -> Result<Self, AmbiguityError> {
        Self::build("sa-rect-l2", false, nominal, radius, support, floor)
    }

    fn build(
        name: &'static str,
        by_state: bool,
        nominal: &Kernel,
        radius: &Radius,
        support: Support,
        floor: f64,
    ) -> Result<Self, AmbiguityError> {
        let nominal = nominal_on_support(nominal, support)?;
        check_floor(name, &nominal, floor)?;
        let p = nominal.pattern().clone();
        let (ns, na) = (p.n_states(), p.n_actions());
        let mut blocks = Vec::new();
        if by_state {
            for s in 0..ns {
                blocks.push((p.state_rows(s), (0..na).map(|a| p.row(s, a)).collect()));
            }
        } else {
            for s in 0..ns {
                for a in 0..na {
                    blocks.push((p.row(s, a), vec![p.row(s, a)]));
                }
            }
        }
        let per = if by_state {
            "state"
        } else {
            "state-action pair"
        };
        let radius = resolve_radius(name, radius, blocks.len(), per, na)?;
        Ok(L2Ball {
            name,
            by_state,
            nominal,
            blocks,
            radius,
            floor,
        })
    }
}

impl L2Ball {
    /// The block (and its radius) holding row `(s, a)`.
    fn block_of(&self, s: usize, a: usize) -> usize {
        if self.by_state {
            s
        } else {
            s * self.nominal.pattern().n_actions() + a
        }
    }

    /// Solves the worst case of block `b` for the direction `d` (one entry per block entry):
    /// writes the block's rows into `xi`. Returns the path parameter `t` (`∞` when saturated).
    fn block_worst(
        &self,
        b: usize,
        d: &[f64],
        xi: &mut KernelRows<'_>,
        sc: &mut BallScratch,
    ) -> f64 {
        let (range, rows) = &self.blocks[b];
        let x0 = &self.nominal.values()[range.clone()];
        solve_path(
            &mut xi[range.clone()],
            x0,
            d,
            rows,
            range.start,
            self.radius[b],
            self.floor,
            None,
            sc,
        )
    }

    /// Along the path `x(t) = Π(ξ⁰_row + t v_row)` of row `(s, a)` alone: `(⟨x, v⟩, ‖x − ξ⁰‖²)`.
    fn row_path(
        &self,
        s: usize,
        a: usize,
        obj: Objective<'_>,
        t: f64,
        out: &mut [f64],
        sort: &mut Vec<f64>,
    ) -> (f64, f64) {
        let p = self.nominal.pattern();
        let r = p.row(s, a);
        let x0 = &self.nominal.values()[r.clone()];
        let (v, cols) = (obj.v, &obj.cols(p)[r.clone()]);
        // Shifted by −t·max v (the projection ignores a constant shift) so that a large t
        // does not cancel the row's mass above the floor away.
        let top = cols
            .iter()
            .map(|&c| v[c as usize])
            .fold(f64::NEG_INFINITY, f64::max);
        for (i, &c) in cols.iter().enumerate() {
            out[i] = x0[i] + t * (v[c as usize] - top);
        }
        simplex::project_floor(&mut out[..r.len()], self.floor, 1.0, sort);
        let q = cols
            .iter()
            .enumerate()
            .map(|(i, &c)| out[i] * v[c as usize])
            .sum();
        let r2 = out[..r.len()]
            .iter()
            .zip(x0)
            .map(|(a, b)| (a - b) * (a - b))
            .sum();
        (q, r2)
    }
}

impl RectangularSet for L2Ball {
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
        _sc: &mut OracleScratch,
    ) -> f64 {
        let p = self.nominal.pattern().clone();
        let b = self.block_of(s, a);
        let range = self.blocks[b].0.clone();
        let row = p.row(s, a);
        let d: Vec<f64> = range
            .clone()
            .map(|k| {
                if row.contains(&k) {
                    obj.v[obj.cols(&p)[k] as usize]
                } else {
                    0.0
                }
            })
            .collect();
        let mut sc = BallScratch::default();
        self.block_worst(b, &d, xi, &mut sc);
        // Rows other than (s, a) stay nominal.
        let x0 = self.nominal.values();
        for k in range {
            if !row.contains(&k) {
                xi[k] = x0[k];
            }
        }
        row.map(|k| xi[k] * obj.v[obj.cols(&p)[k] as usize]).sum()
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
        let p = self.nominal.pattern().clone();
        let mut d = vec![0.0; p.state_rows(s).len()];
        let off = p.state_rows(s).start;
        for a in 0..p.n_actions() {
            for k in p.row(s, a) {
                d[k - off] = w[a] * obj.v[obj.cols(&p)[k] as usize];
            }
        }
        let mut bs = BallScratch::default();
        self.block_worst(s, &d, xi, &mut bs);
        (0..p.n_actions())
            .map(|a| {
                w[a] * p
                    .row(s, a)
                    .map(|k| xi[k] * obj.v[obj.cols(&p)[k] as usize])
                    .sum::<f64>()
            })
            .sum()
    }

    /// s-rectangular: `max_ε min_a g_a(ε_a)` over `Σ ε_a² ≤ κ²`, by bisection on the level `u`;
    /// each action reaches `u` at a point `t_a` of its row path, and the agent weights are
    /// `π_a ∝ t_a` (the row's marginal value per unit of squared radius is `γ/(2 t_a)`).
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
        let p = self.nominal.pattern().clone();
        let na = p.n_actions();
        let k2 = self.radius[s].powi(2);
        let width = (0..na).map(|a| p.row(s, a).len()).max().unwrap_or(0);
        let mut out = vec![0.0; width];
        let mut sort = Vec::new();
        let v = obj.v;
        let cols = obj.cols(&p);
        // Each row's path end: the t after which it no longer moves.
        let mut t_end = vec![0.0; na];
        let mut g0 = vec![0.0; na];
        let mut gend = vec![0.0; na];
        let vmax = v.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        for a in 0..na {
            g0[a] = cost[a] + gamma * self.row_path(s, a, obj, 0.0, &mut out, &mut sort).0;
            let mut t = if vmax > 0.0 { 1e-3 / vmax } else { 0.0 };
            let mut prev = self.row_path(s, a, obj, t, &mut out, &mut sort).0;
            while t > 0.0 && t < 1e300 {
                let cur = self.row_path(s, a, obj, 2.0 * t, &mut out, &mut sort).0;
                if (cur - prev).abs() <= 1e-15 * cur.abs().max(1e-300) {
                    break;
                }
                prev = cur;
                t *= 2.0;
            }
            t_end[a] = t;
            gend[a] = cost[a] + gamma * self.row_path(s, a, obj, t, &mut out, &mut sort).0;
        }
        // The path parameter where row a reaches level u (0 if it starts above it).
        let mut reach = |a: usize, u: f64| -> (f64, f64) {
            if g0[a] >= u {
                return (0.0, 0.0);
            }
            let target = (u - cost[a]) / gamma;
            let (mut lo, mut hi) = (0.0, t_end[a]);
            for _ in 0..200 {
                let mid = 0.5 * (lo + hi);
                if mid <= lo || mid >= hi {
                    break;
                }
                if self.row_path(s, a, obj, mid, &mut out, &mut sort).0 >= target {
                    hi = mid;
                } else {
                    lo = mid;
                }
            }
            (hi, self.row_path(s, a, obj, hi, &mut out, &mut sort).1)
        };
        let spend = |u: f64, reach: &mut dyn FnMut(usize, f64) -> (f64, f64)| -> f64 {
            (0..na).map(|a| reach(a, u).1).sum()
        };
        let u_lo = g0.iter().copied().fold(f64::INFINITY, f64::min);
        let (a_end, u_hi) = (0..na)
            .map(|a| (a, gend[a]))
            .fold((0, f64::INFINITY), |b, x| if x.1 < b.1 { x } else { b });
        pi[..na].fill(0.0);
        let mut ts = vec![0.0; na];
        if spend(u_hi, &mut reach) <= k2 {
            // Nature can push every action up to the lowest saturated value: that action wins.
            pi[a_end] = 1.0;
            for a in 0..na {
                ts[a] = reach(a, u_hi).0;
            }
            ts[a_end] = t_end[a_end];
        } else {
            let (mut lo, mut hi) = (u_lo, u_hi);
            for _ in 0..200 {
                let mid = 0.5 * (lo + hi);
                if mid <= lo || mid >= hi {
                    break;
                }
                if spend(mid, &mut reach) <= k2 {
                    lo = mid;
                } else {
                    hi = mid;
                }
            }
            let total: f64 = (0..na).map(|a| reach(a, lo).0).sum();
            for a in 0..na {
                ts[a] = reach(a, lo).0;
                pi[a] = if total > 0.0 { ts[a] / total } else { 0.0 };
            }
            if total == 0.0 {
                // κ = 0 (or no action below the level): the best nominal action.
                let best = (0..na).fold(0, |b, a| if g0[a] < g0[b] { a } else { b });
                pi[best] = 1.0;
            }
        }
        let mut value = 0.0;
        let x0 = self.nominal.values();
        for a in 0..na {
            let r = p.row(s, a);
            if ts[a] > 0.0 {
                self.row_path(s, a, obj, ts[a], &mut out, &mut sort);
                xi[r.clone()].copy_from_slice(&out[..r.len()]);
            } else {
                xi[r.clone()].copy_from_slice(&x0[r.clone()]);
            }
            let q: f64 = r.map(|k| xi[k] * v[cols[k] as usize]).sum();
            value += pi[a] * (cost[a] + gamma * q);
        }
        value
    }
}

impl AmbiguitySet for L2Ball {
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
        // Blocks are states (s-rectangular) or rows (sa-rectangular), in order.
        let per = self.blocks.len() / self.nominal.pattern().n_states().max(1);
        let blocks = states.start * per..states.end * per;
        let mut scratch = BallScratch::default();
        for ((range, rows), &kappa) in self.blocks[blocks.clone()].iter().zip(&self.radius[blocks])
        {
            let x0 = &self.nominal.values()[range.clone()];
            scratch.d.clear();
            scratch
                .d
                .extend(xi[range.clone()].iter().zip(x0).map(|(y, a)| y - a));
            let d = std::mem::take(&mut scratch.d);
            solve_path(
                &mut xi[range.clone()],
                x0,
                &d,
                rows,
                range.start,
                kappa,
                self.floor,
                Some(1.0),
                &mut scratch,
            );
            scratch.d = d;
        }
        true
    }
    fn contains(&self, xi: &[f64], tol: f64) -> bool {
        let x0 = self.nominal.values();
        self.blocks
            .iter()
            .zip(&self.radius)
            .all(|((range, rows), &kappa)| {
                let rows_ok = rows.iter().all(|r| {
                    (xi[r.clone()].iter().sum::<f64>() - 1.0).abs() <= tol
                        && xi[r.clone()].iter().all(|&v| v >= self.floor - tol)
                });
                let dist: f64 = range
                    .clone()
                    .map(|k| (xi[k] - x0[k]).powi(2))
                    .sum::<f64>()
                    .sqrt();
                rows_ok && dist <= kappa + tol
            })
    }
}

/// Euclidean projection of `y` onto `{every row in the floored simplex} ∩ {‖x − x0‖₂ ≤ κ}` (one
/// ball over all rows), in place; `rows` are ranges of `y`. `x0` must satisfy the row
/// constraints. Used for trust-region steps on direct policies.
pub fn project_simplices_ball(
    y: &mut [f64],
    x0: &[f64],
    rows: &[std::ops::Range<usize>],
    kappa: f64,
    floor: f64,
) {
    let d: Vec<f64> = y.iter().zip(x0).map(|(a, b)| a - b).collect();
    solve_path(
        y,
        x0,
        &d,
        rows,
        0,
        kappa,
        floor,
        Some(1.0),
        &mut BallScratch::default(),
    );
}

#[derive(Default)]
struct BallScratch {
    d: Vec<f64>,
    x: Vec<f64>,
    sort: Vec<f64>,
}

/// The point `x(t) = Π_rows(x0 + t d)` with `‖x(t) − x0‖ = κ` (or the end of the path when
/// it stays inside the ball), written into `y`. With `t_max = Some(1)` and `d = y − x0` this is
/// the exact projection of `y` onto `{rows in the floored simplex} ∩ {‖x − x0‖ ≤ κ}` (KKT:
/// `t = 1/(1+η)`); with `t_max = None` it is the worst case of the linear objective `⟨d, x⟩`
/// (KKT: `t = 1/η`). `‖x(t) − x0‖` is nondecreasing in `t`, and on a piece where every row's
/// active set is fixed `‖x(t) − x0‖²` is a quadratic in `t`, so a bracketing search ends with
/// an exact root. Returns `t` (`∞` if the path ends inside the ball).
#[allow(clippy::too_many_arguments)]
fn solve_path(
    y: &mut [f64],
    x0: &[f64],
    d: &[f64],
    rows: &[std::ops::Range<usize>],
    offset: usize,
    kappa: f64,
    floor: f64,
    t_max: Option<f64>,
    sc: &mut BallScratch,
) -> f64 {
    let eval = |t: f64, x: &mut Vec<f64>, sort: &mut Vec<f64>| -> (f64, f64, f64, f64) {
        // Returns ‖x(t) − x0‖² and the coefficients (A, B, C) of that quadratic on t's piece.
        // On the worst-case path (t unbounded) each row is shifted by −t·max(d_row) before the
        // projection (which a constant shift does not change): for large t, x0 + t d − τ would
        // cancel catastrophically and lose the row's mass above the floor. Projections (t ≤ 1)
        // need no shift and keep their rounding.
        x.clear();
        if t_max.is_some() {
            x.extend(x0.iter().zip(d).map(|(a, b)| a + t * b));
        } else {
            x.extend_from_slice(x0);
            for r in rows {
                let r = r.start - offset..r.end - offset;
                let top = d[r.clone()]
                    .iter()
                    .copied()
                    .fold(f64::NEG_INFINITY, f64::max);
                for k in r {
                    x[k] += t * (d[k] - top);
                }
            }
        }
        let (mut qa, mut qb, mut qc) = (0.0, 0.0, 0.0);
        for r in rows {
            let r = r.start - offset..r.end - offset;
            let len = r.len();
            let m = 1.0 - floor * len as f64;
            let tau = simplex::threshold(&x[r.clone()], floor, m, sort);
            // On the active set A, x = x0 + t d − τ(t) with τ(t) = α + β t affine.
            let (mut n_act, mut sum_x0, mut sum_d) = (0usize, 0.0, 0.0);
            for k in r.clone() {
                if x[k] - floor - tau > 0.0 {
                    n_act += 1;
                    sum_x0 += x0[k] - floor;
                    sum_d += d[k];
                }
            }
            let alpha = (sum_x0 - m) / n_act.max(1) as f64;
            let beta = sum_d / n_act.max(1) as f64;
            for k in r {
                let v = x[k] - floor - tau;
                if v > 0.0 {
                    x[k] = v + floor;
                    // x − x0 = t (d − β) − α
                    let u = d[k] - beta;
                    qa += u * u;
                    qb += -2.0 * u * alpha;
                    qc += alpha * alpha;
                } else {
                    x[k] = floor;
                    qc += (x0[k] - floor).powi(2);
                }
            }
        }
        let dist2: f64 = x.iter().zip(x0).map(|(a, b)| (a - b) * (a - b)).sum();
        (dist2, qa, qb, qc)
    };
    let k2 = kappa * kappa;
    let hi = match t_max {
        Some(t) => {
            let (d1, ..) = eval(t, &mut sc.x, &mut sc.sort);
            if d1 <= k2 {
                y.copy_from_slice(&sc.x);
                return t;
            }
            t
        }
        None => {
            // Double t until the path leaves the ball or stops moving (it is piecewise linear
            // and ends once every row sits on its best entries).
            let dmax = d.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            if dmax == 0.0 {
                y.copy_from_slice(x0);
                return f64::INFINITY;
            }
            let mut t = 1e-3 / dmax;
            let mut prev = eval(t, &mut sc.x, &mut sc.sort).0;
            loop {
                if prev > k2 {
                    break t;
                }
                let cur = eval(2.0 * t, &mut sc.x, &mut sc.sort).0;
                t *= 2.0;
                if cur <= k2 && (cur - prev).abs() <= 1e-15 * cur.max(1e-300) || t > 1e300 {
                    y.copy_from_slice(&sc.x);
                    return f64::INFINITY;
                }
                prev = cur;
            }
        }
    };
    if kappa == 0.0 {
        y.copy_from_slice(x0);
        return 0.0;
    }
    let (mut lo, mut hi) = (0.0f64, hi);
    let mut t = 0.5 * hi;
    // `‖x(t) − x0‖²` while `sc.x` holds `x(t)` for the current `t` (the search usually ends
    // on a point it has just evaluated, which need not be evaluated again).
    let mut at_t = None;
    for _ in 0..200 {
        let (dd, qa, qb, qc) = eval(t, &mut sc.x, &mut sc.sort);
        at_t = Some(dd);
        if (dd - k2).abs() <= 1e-13 * k2 {
            break;
        }
        if dd > k2 {
            hi = t;
        } else {
            lo = t;
        }
        // Root of the piece's quadratic qa t² + qb t + qc = κ²; accept it when it stays inside
        // the bracket, otherwise bisect.
        let disc = qb * qb - 4.0 * qa * (qc - k2);
        let cand = if qa > 0.0 && disc >= 0.0 {
            (-qb + disc.sqrt()) / (2.0 * qa)
        } else {
            f64::NAN
        };
        t = if cand > lo && cand < hi && cand != t {
            cand
        } else {
            0.5 * (lo + hi)
        };
        at_t = None;
        if hi - lo <= 4.0 * f64::EPSILON * hi {
            break;
        }
    }
    let dd = match at_t {
        Some(dd) => dd,
        None => eval(t, &mut sc.x, &mut sc.sort).0,
    };
    if dd > k2 * (1.0 + 1e-12) {
        // Never leave the ball through rounding: fall back to the feasible end of the bracket.
        eval(lo, &mut sc.x, &mut sc.sort);
        t = lo;
    }
    y.copy_from_slice(&sc.x);
    t
}
