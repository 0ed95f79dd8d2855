//! `sa-rect-kl`: `KL(ξ(s,a,·) ‖ ξ⁰(s,a,·)) ≤ t_{s,a}` (SPEC §3).
//!
//! Worst case by the one-dimensional dual: the maximizer of `⟨p, v⟩` is the exponential tilt
//! `p ∝ ξ⁰ e^{v/β}` with `β` the root of `KL(p_β ‖ ξ⁰) = t` (bisection in `log β`). Projection by
//! the Lagrangian: `p + η log p = y − μ − η + η log ξ⁰` per entry (a Lambert-type equation solved
//! by Newton), `μ` for the row sum and `η` for the divergence budget, both by safeguarded Newton
//! (see `project_kl`).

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

/// Root of `e^u + η u = z` (u = log p) by Newton from `u` (the function is convex and
/// increasing: from the left the first step lands right of the root, then the iterates fall
/// monotonically).
fn lambert_log(eta: f64, z: f64, mut u: f64) -> f64 {
    if !u.is_finite() {
        u = (z.max(0.0) + 1.0).ln();
    }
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

/// For a multiplier `η > 0` of the divergence: the KKT point `x_i(μ) = e^{u_i}` with
/// `e^{u_i} + η u_i = y_i − μ − η + η log q_i` and `Σ x = 1`, found by Newton on `μ`
/// (`Σ x(μ)` is convex and decreasing, `d x_i/dμ = −x_i/(x_i + η)`), warm-started from `mu`
/// and the logs `u`. Returns `μ`; `x` holds the point (normalized).
fn kl_point(ys: &[f64], lq: &[f64], eta: f64, mut mu: f64, u: &mut [f64], x: &mut [f64]) -> f64 {
    let sum_at = |mu: f64, u: &mut [f64], x: &mut [f64]| -> (f64, f64) {
        let (mut total, mut slope) = (0.0, 0.0);
        for j in 0..ys.len() {
            u[j] = lambert_log(eta, ys[j] - mu - eta + eta * lq[j], u[j]);
            x[j] = u[j].exp();
            total += x[j];
            slope -= x[j] / (x[j] + eta);
        }
        (total, slope)
    };
    // A bracket [lo, hi] of the root of Σ x(μ) = 1, and Newton inside it.
    let (mut lo, mut hi) = (f64::NEG_INFINITY, f64::INFINITY);
    for _ in 0..400 {
        let (total, slope) = sum_at(mu, u, x);
        let g = total - 1.0;
        if g > 0.0 {
            lo = mu;
        } else {
            hi = mu;
        }
        if g.abs() <= 1e-15 {
            break;
        }
        let mut next = mu - g / slope;
        if !(next > lo && next < hi && next.is_finite()) {
            next = match (lo.is_finite(), hi.is_finite()) {
                (true, true) => 0.5 * (lo + hi),
                (true, false) => lo + (lo.abs() + 1.0),
                _ => hi - (hi.abs() + 1.0),
            };
        }
        if next == mu || (lo.is_finite() && hi.is_finite() && hi - lo <= 1e-16 * hi.abs().max(1.0))
        {
            break;
        }
        mu = next;
    }
    let total: f64 = x.iter().sum();
    x.iter_mut().for_each(|v| *v /= total);
    mu
}

/// Euclidean projection of `y` onto `{p ∈ Δ, KL(p ‖ q) ≤ t}`; writes `out`.
///
/// The divergence's multiplier `η` solves `KL(x(η) ‖ q) = t`, decreasing in `η` with
/// `dKL/dη = −Σ w_i (ℓ_i − ℓ̄)²` (`ℓ_i = log(x_i/q_i) + 1`, `w_i = x_i/(x_i + η)`, `ℓ̄` their
/// `w`-mean), by safeguarded Newton; each `x(η)` by Newton on `μ` ([`kl_point`]), warm-started
/// from the previous `η`'s. The result is on the feasible side (`KL ≤ t`).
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
    let lq: Vec<f64> = qs.iter().map(|v| v.ln()).collect();
    let m = ys.len();
    let mut u = vec![f64::NAN; m];
    let mut mu = 0.0;
    // φ(η) − t and φ'(η) at the point x(η).
    let at = |eta: f64, mu: &mut f64, u: &mut [f64], x: &mut [f64]| -> (f64, f64) {
        *mu = kl_point(&ys, &lq, eta, *mu, u, x);
        let phi = kl_divergence(x, &qs) - t;
        let (mut sw, mut swl) = (0.0, 0.0);
        for j in 0..m {
            let w = x[j] / (x[j] + eta);
            let l = if x[j] > 0.0 {
                (x[j] / qs[j]).ln() + 1.0
            } else {
                0.0
            };
            sw += w;
            swl += w * l;
        }
        let lbar = if sw > 0.0 { swl / sw } else { 0.0 };
        let d: f64 = (0..m)
            .map(|j| {
                let w = x[j] / (x[j] + eta);
                let l = if x[j] > 0.0 {
                    (x[j] / qs[j]).ln() + 1.0
                } else {
                    0.0
                };
                -w * (l - lbar) * (l - lbar)
            })
            .sum();
        (phi, d)
    };
    // Bracket: lo infeasible (η → 0 is the plain projection), hi feasible.
    let (mut lo, mut hi) = (0.0f64, f64::INFINITY);
    let mut eta = 1.0f64;
    let mut best: Option<(f64, Vec<f64>)> = None;
    for _ in 0..400 {
        let (phi, d) = at(eta, &mut mu, &mut u, &mut x);
        if phi > 0.0 {
            lo = eta;
        } else {
            hi = eta;
            best = Some((eta, x.clone()));
            if phi >= -1e-13 * t.max(1e-300) {
                break;
            }
        }
        let mut next = eta - phi / d;
        if !(next > lo && next < hi && next.is_finite()) {
            next = if hi.is_finite() {
                if lo > 0.0 {
                    (lo * hi).sqrt()
                } else {
                    0.5 * hi
                }
            } else {
                4.0 * lo.max(eta)
            };
        }
        if hi.is_finite() && hi - lo <= 1e-15 * hi {
            break;
        }
        if next > 1e300 {
            break;
        }
        eta = next;
    }
    let x = match best {
        Some((_, x)) => x,
        None => {
            at(hi.min(1e300), &mut mu, &mut u, &mut x);
            x
        }
    };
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
        let ns = self.nominal.pattern().n_states();
        self.project_states(0..ns, &mut KernelRows::whole(xi));
    }
    fn project_states(&self, states: std::ops::Range<usize>, xi: &mut KernelRows<'_>) -> bool {
        let p = self.nominal.pattern().clone();
        let q = self.nominal.values();
        let mut out = Vec::new();
        for s in states {
            for a in 0..p.n_actions() {
                let r = p.row(s, a);
                out.resize(r.len(), 0.0);
                project_kl(&xi[r.clone()], &q[r.clone()], self.t(s, a), &mut out);
                xi[r].copy_from_slice(&out);
            }
        }
        true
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
