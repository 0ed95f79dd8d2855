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

/// The shift `τ` with `Σ max(x − floor − τ, 0) = m`, by Michelot's active-set method: the
/// active set only shrinks and `τ` only grows, so it ends exactly after a few passes (no sort).
pub(crate) fn threshold(x: &[f64], floor: f64, m: f64, scratch: &mut Vec<f64>) -> f64 {
    scratch.clear();
    scratch.extend(x.iter().map(|v| v - floor));
    let mut tau = (scratch.iter().sum::<f64>() - m) / scratch.len() as f64;
    loop {
        let before = scratch.len();
        scratch.retain(|&v| v > tau);
        if scratch.len() == before || scratch.is_empty() {
            return tau;
        }
        tau = (scratch.iter().sum::<f64>() - m) / scratch.len() as f64;
    }
}

/// Projects onto the probability simplex.
pub fn project(x: &mut [f64]) {
    let mut s = Vec::with_capacity(x.len());
    project_floor(x, 0.0, 1.0, &mut s);
}
