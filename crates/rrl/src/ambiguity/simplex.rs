//! Euclidean projection onto a (floored, scaled) simplex.

/// Projects `x` onto `{y : y ≥ floor, Σ y = mass}` in place (sort-based, exact).
/// `scratch` is reused between calls. Needs `floor * len ≤ mass`.
pub fn project_floor(x: &mut [f64], floor: f64, mass: f64, scratch: &mut Vec<f64>) {
    let n = x.len();
    if n == 0 {
        return;
    }
    let m = mass - floor * n as f64;
    let tau = threshold(x, floor, m, scratch);
    for v in x.iter_mut() {
        *v = (*v - floor - tau).max(0.0) + floor;
    }
}

/// The shift `τ` with `Σ max(x − floor − τ, 0) = m`.
pub(crate) fn threshold(x: &[f64], floor: f64, m: f64, scratch: &mut Vec<f64>) -> f64 {
    scratch.clear();
    scratch.extend(x.iter().map(|v| v - floor));
    scratch.sort_unstable_by(|a, b| b.total_cmp(a));
    let mut cum = 0.0;
    let mut tau = scratch[0] - m;
    for (i, &u) in scratch.iter().enumerate() {
        cum += u;
        let t = (cum - m) / (i + 1) as f64;
        if u - t > 0.0 {
            tau = t;
        } else {
            break;
        }
    }
    tau
}

/// Projects onto the probability simplex.
pub fn project(x: &mut [f64]) {
    let mut s = Vec::with_capacity(x.len());
    project_floor(x, 0.0, 1.0, &mut s);
}
