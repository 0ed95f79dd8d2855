//! Euclidean balls intersected with the kernel simplices: `sa-rect-l2` (one ball per row) and
//! `s-rect-l2` (one Frobenius ball per state, the paper's experiment).

use super::{
    check_floor, nominal_on_support, resolve_radius, simplex, AmbiguityError, AmbiguitySet, Radius,
    Support,
};
use crate::model::Kernel;

/// `{ξ : rows in the simplex, ξ ≥ floor, ‖ξ_B − ξ⁰_B‖₂ ≤ κ_B}` for blocks `B` that are rows
/// (`sa-rect-l2`) or states (`s-rect-l2`).
#[derive(Clone, Debug)]
pub struct L2Ball {
    name: &'static str,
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
        let nominal = nominal_on_support(nominal, support);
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
            nominal,
            blocks,
            radius,
            floor,
        })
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
        let mut scratch = BallScratch::default();
        for ((range, rows), &kappa) in self.blocks.iter().zip(&self.radius) {
            let x0 = &self.nominal.values()[range.clone()];
            project_block(
                &mut xi[range.clone()],
                x0,
                rows,
                range.start,
                kappa,
                self.floor,
                &mut scratch,
            );
        }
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

#[derive(Default)]
struct BallScratch {
    y: Vec<f64>,
    x: Vec<f64>,
    sort: Vec<f64>,
}

/// Exact projection of block `y` onto `{rows in the floored simplex} ∩ {‖x − x0‖ ≤ κ}`.
///
/// KKT: `x(t) = Π_rows(x0 + t (y − x0))` with `t = 1/(1+η)`, `η` the ball's multiplier, and
/// `‖x(t) − x0‖` nondecreasing in `t`. Within a piece where every row's active set is fixed,
/// `‖x(t) − x0‖²` is a quadratic in `t`, so a bracketing search ends with an exact root.
fn project_block(
    y: &mut [f64],
    x0: &[f64],
    rows: &[std::ops::Range<usize>],
    offset: usize,
    kappa: f64,
    floor: f64,
    sc: &mut BallScratch,
) {
    sc.y.clear();
    sc.y.extend_from_slice(y);
    let eval =
        |t: f64, x: &mut Vec<f64>, sort: &mut Vec<f64>, yv: &[f64]| -> (f64, f64, f64, f64) {
            // Returns ‖x(t) − x0‖² and the coefficients (A, B, C) of that quadratic on t's piece.
            x.clear();
            x.extend(x0.iter().zip(yv).map(|(a, b)| a + t * (b - a)));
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
                        sum_d += yv[k] - x0[k];
                    }
                }
                let alpha = (sum_x0 - m) / n_act.max(1) as f64;
                let beta = sum_d / n_act.max(1) as f64;
                for k in r {
                    let v = x[k] - floor - tau;
                    if v > 0.0 {
                        x[k] = v + floor;
                        // x − x0 = t (d − β) − α
                        let u = yv[k] - x0[k] - beta;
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
    let (d1, ..) = eval(1.0, &mut sc.x, &mut sc.sort, &sc.y);
    if d1 <= k2 {
        y.copy_from_slice(&sc.x);
        return;
    }
    if kappa == 0.0 {
        y.copy_from_slice(x0);
        return;
    }
    let (mut lo, mut hi) = (0.0f64, 1.0f64);
    let mut t = 0.5;
    for _ in 0..200 {
        let (d, qa, qb, qc) = eval(t, &mut sc.x, &mut sc.sort, &sc.y);
        if (d - k2).abs() <= 1e-13 * k2 {
            break;
        }
        if d > k2 {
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
        if hi - lo <= 4.0 * f64::EPSILON * hi {
            break;
        }
    }
    let (d, ..) = eval(t, &mut sc.x, &mut sc.sort, &sc.y);
    if d > k2 * (1.0 + 1e-12) {
        // (only reachable when the bracket collapsed without an exact piece)
        // Never leave the ball through rounding: fall back to the feasible end of the bracket.
        eval(lo, &mut sc.x, &mut sc.sort, &sc.y);
    }
    y.copy_from_slice(&sc.x);
}
