//! `sa-rect-kl`: `KL(ξ(s,a,·) ‖ ξ⁰(s,a,·)) ≤ t_{s,a}` (SPEC §3).
//!
//! Worst case by the one-dimensional dual: the maximizer of `⟨p, v⟩` is the exponential tilt
//! `p ∝ ξ⁰ e^{v/β}` with `β` the root of `KL(p_β ‖ ξ⁰) = t` (bisection in `log β`). Projection by
//! the Lagrangian: `p + η log p = y − μ − η + η log ξ⁰` per entry (a Lambert-type equation solved
//! by Newton), `μ` for the row sum and `η` for the divergence budget, both by bisection.

use super::{
    nominal_on_support, resolve_radius, simplex, AmbiguityError, AmbiguitySet, Objective,
    OracleScratch, Radius, RectangularSet, Rectangularity, Support,
};
use crate::ambiguity::KernelRows;
use crate::model::Kernel;

/// The KL ball around each nominal row. Entries where the nominal row is 0 stay 0.
#[derive(Clone, Debug)]
pub struct KlBall {
    nominal: Kernel,
    radius: Vec<f64>,
}

/// `KL(p ‖ q) = Σ p log(p/q)` (with `0 log 0 = 0`; `∞` if `p` leaves the support of `q`).
pub fn kl_divergence(p: &[f64], q: &[f64]) -> f64 {
    p.iter()
        .zip(q)
        .map(|(&a, &b)| {
            if a <= 0.0 {
                0.0
            } else if b <= 0.0 {
                f64::INFINITY
            } else {
                a * (a / b).ln()
            }
        })
        .sum()
}

impl KlBall {
    /// `sa-rect-kl`. A floor is not supported (the tilt has no closed form under one).
    pub fn sa_rect(
        nominal: &Kernel,
        radius: &Radius,
        support: Support,
        floor: f64,
    ) -> Result<Self, AmbiguityError> {
        if floor != 0.0 {
            return Err(AmbiguityError::Unsupported {
                set: "sa-rect-kl",
                reason: format!("floor {floor} is not supported (use floor = 0)"),
            });
        }
        let nominal = nominal_on_support(nominal, support)?;
        let p = nominal.pattern();
        let radius = resolve_radius(
            "sa-rect-kl",
            radius,
            p.n_states() * p.n_actions(),
            "state-action pair",
            p.n_actions(),
        )?;
        Ok(KlBall { nominal, radius })
    }

    fn t(&self, s: usize, a: usize) -> f64 {
        self.radius[s * self.nominal.pattern().n_actions() + a]
    }
}

/// The worst row for `v` (values per entry) around `q` within KL radius `t`; writes `out`.
pub(crate) fn tilt_worst(q: &[f64], v: &[f64], t: f64, out: &mut [f64]) {
    let vmax = q
        .iter()
        .zip(v)
        .filter(|(&qi, _)| qi > 0.0)
        .map(|(_, &vi)| vi)
        .fold(f64::NEG_INFINITY, f64::max);
    let vmin = q
        .iter()
        .zip(v)
        .filter(|(&qi, _)| qi > 0.0)
        .map(|(_, &vi)| vi)
        .fold(f64::INFINITY, f64::min);
    let tilt = |beta: f64, out: &mut [f64]| {
        let mut z = 0.0;
        for i in 0..q.len() {
            out[i] = if q[i] > 0.0 {
                q[i] * ((v[i] - vmax) / beta).exp()
            } else {
                0.0
            };
            z += out[i];
        }
        for o in out.iter_mut() {
            *o /= z;
        }
    };
    if t <= 0.0 || vmax - vmin <= 0.0 {
        out.copy_from_slice(q);
        return;
    }
    let p_top: f64 = q
        .iter()
        .zip(v)
        .filter(|(&qi, &vi)| qi > 0.0 && vi == vmax)
        .map(|(&qi, _)| qi)
        .sum();
    if -p_top.ln() <= t {
        for i in 0..q.len() {
            out[i] = if q[i] > 0.0 && v[i] == vmax {
                q[i] / p_top
            } else {
                0.0
            };
        }
        return;
    }
    // KL(p_β ‖ q) falls from −log q(top) (β → 0) to 0 (β → ∞); bracket in log β.
    let spread = vmax - vmin;
    let (mut lo, mut hi) = ((spread * 1e-3).ln(), spread.ln());
    for _ in 0..200 {
        tilt(lo.exp(), out);
        if kl_divergence(out, q) > t {
            break;
        }
        lo -= 4.0;
    }
    for _ in 0..200 {
        tilt(hi.exp(), out);
        if kl_divergence(out, q) <= t {
            break;
        }
        hi += 4.0;
    }
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        tilt(mid.exp(), out);
        if kl_divergence(out, q) > t {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    tilt(hi.exp(), out);
}

/// Root of `e^u + η u = z` (u = log p), by Newton from the right (monotone on a convex
/// increasing function).
fn lambert_log(eta: f64, z: f64) -> f64 {
    let mut u = (z.max(0.0) + 1.0).ln();
    for _ in 0..200 {
        let e = u.exp();
        let step = (e + eta * u - z) / (e + eta);
        u -= step;
        if step.abs() <= 1e-15 * u.abs().max(1.0) {
            break;
        }
    }
    u
}

/// Euclidean projection of `y` onto `{p ∈ Δ, KL(p ‖ q) ≤ t}`; writes `out`.
pub(crate) fn project_kl(y: &[f64], q: &[f64], t: f64, out: &mut [f64]) {
    let n = y.len();
    let support: Vec<usize> = (0..n).filter(|&i| q[i] > 0.0).collect();
    out.fill(0.0);
    let ys: Vec<f64> = support.iter().map(|&i| y[i]).collect();
    let qs: Vec<f64> = support.iter().map(|&i| q[i]).collect();
    let mut x = ys.clone();
    simplex::project(&mut x);
    if kl_divergence(&x, &qs) <= t {
        for (j, &i) in support.iter().enumerate() {
            out[i] = x[j];
        }
        return;
    }
    // For a multiplier η > 0: x_i(μ) decreasing in μ; Σ x_i(μ) = 1 by bisection.
    let at = |eta: f64, x: &mut [f64]| {
        let sum_at = |mu: f64, x: &mut [f64]| -> f64 {
            let mut total = 0.0;
            for j in 0..ys.len() {
                x[j] = lambert_log(eta, ys[j] - mu - eta + eta * qs[j].ln()).exp();
                total += x[j];
            }
            total
        };
        let (mut lo, mut hi) = (-1.0, 1.0);
        while sum_at(lo, x) < 1.0 {
            lo = 2.0 * lo - 1.0;
        }
        while sum_at(hi, x) > 1.0 {
            hi = 2.0 * hi + 1.0;
        }
        for _ in 0..200 {
            let mid = 0.5 * (lo + hi);
            if mid <= lo || mid >= hi {
                break;
            }
            if sum_at(mid, x) > 1.0 {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        sum_at(hi, x);
        let total: f64 = x.iter().sum();
        for v in x.iter_mut() {
            *v /= total;
        }
    };
    let (mut lo, mut hi) = (0.0f64, 1.0f64);
    loop {
        at(hi, &mut x);
        if kl_divergence(&x, &qs) <= t || hi > 1e300 {
            break;
        }
        lo = hi;
        hi *= 4.0;
    }
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        at(mid, &mut x);
        if kl_divergence(&x, &qs) > t {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    at(hi, &mut x);
    for (j, &i) in support.iter().enumerate() {
        out[i] = x[j];
    }
}

impl AmbiguitySet for KlBall {
    fn name(&self) -> &'static str {
        "sa-rect-kl"
    }
    fn nominal(&self) -> &Kernel {
        &self.nominal
    }
    fn project(&self, xi: &mut [f64]) {
        let p = self.nominal.pattern().clone();
        let q = self.nominal.values();
        let mut out = Vec::new();
        for s in 0..p.n_states() {
            for a in 0..p.n_actions() {
                let r = p.row(s, a);
                out.resize(r.len(), 0.0);
                project_kl(&xi[r.clone()], &q[r.clone()], self.t(s, a), &mut out);
                xi[r].copy_from_slice(&out);
            }
        }
    }
    fn contains(&self, xi: &[f64], tol: f64) -> bool {
        let p = self.nominal.pattern();
        let q = self.nominal.values();
        (0..p.n_states()).all(|s| {
            (0..p.n_actions()).all(|a| {
                let r = p.row(s, a);
                let row = &xi[r.clone()];
                // Off the nominal support an entry must be (numerically) zero; on it, the
                // divergence counts the entry's non-negative part.
                let kl: f64 = r
                    .clone()
                    .filter(|&k| q[k] > 0.0 && xi[k] > 0.0)
                    .map(|k| xi[k] * (xi[k] / q[k]).ln())
                    .sum();
                (row.iter().sum::<f64>() - 1.0).abs() <= tol
                    && row.iter().all(|&v| v >= -tol)
                    && r.clone().all(|k| q[k] > 0.0 || xi[k].abs() <= tol)
                    && kl <= self.t(s, a) + tol
            })
        })
    }
}

impl RectangularSet for KlBall {
    fn rectangularity(&self) -> Rectangularity {
        Rectangularity::StateAction
    }
    fn row_worst(
        &self,
        s: usize,
        a: usize,
        obj: Objective<'_>,
        xi: &mut KernelRows<'_>,
        sc: &mut OracleScratch,
    ) -> f64 {
        let p = self.nominal.pattern();
        let r = p.row(s, a);
        sc.y.clear();
        sc.y.extend(obj.cols(p)[r.clone()].iter().map(|&c| obj.v[c as usize]));
        tilt_worst(
            &self.nominal.values()[r.clone()],
            &sc.y,
            self.t(s, a),
            &mut xi[r.clone()],
        );
        r.zip(&sc.y).map(|(k, &vk)| xi[k] * vk).sum()
    }
}
