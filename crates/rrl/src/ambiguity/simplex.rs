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
/// Each pass keeps the entries above the current `τ` and sums them as it goes (in order, as
/// `Iterator::sum` would), so the next `τ` needs no pass of its own.
pub(crate) fn threshold(x: &[f64], floor: f64, m: f64, scratch: &mut Vec<f64>) -> f64 {
    let n = x.len();
    let mut tau = (x.iter().map(|v| v - floor).sum::<f64>() - m) / n as f64;
    scratch.clear();
    let mut sum = -0.0;
    for v in x.iter().map(|v| v - floor) {
        if v > tau {
            scratch.push(v);
            sum += v;
        }
    }
    let mut len = scratch.len();
    if len == n || len == 0 {
        return tau;
    }
    loop {
        tau = (sum - m) / len as f64;
        let mut kept = 0;
        sum = -0.0;
        for i in 0..len {
            let v = scratch[i];
            if v > tau {
                scratch[kept] = v;
                kept += 1;
                sum += v;
            }
        }
        if kept == len || kept == 0 {
            return tau;
        }
        len = kept;
    }
}

/// Projects onto the probability simplex.
pub fn project(x: &mut [f64]) {
    let mut s = Vec::with_capacity(x.len());
    project_floor(x, 0.0, 1.0, &mut s);
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    /// Michelot's method pass by pass as first written: a copy, a sum, and `retain` until the
    /// active set stops shrinking.
    fn threshold_by_passes(x: &[f64], floor: f64, m: f64) -> f64 {
        let mut s: Vec<f64> = x.iter().map(|v| v - floor).collect();
        let mut tau = (s.iter().sum::<f64>() - m) / s.len() as f64;
        loop {
            let before = s.len();
            s.retain(|&v| v > tau);
            if s.len() == before || s.is_empty() {
                return tau;
            }
            tau = (s.iter().sum::<f64>() - m) / s.len() as f64;
        }
    }

    /// The one-pass-per-round threshold gives the pass-by-pass method's `τ` bit for bit (rows
    /// with ties, zeros, negative entries, floors and masses of several sizes), and it solves
    /// `Σ max(x − floor − τ, 0) = m` (checked by summing).
    #[test]
    fn the_fused_threshold_is_michelots_bit_for_bit() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut scratch = Vec::new();
        for case in 0..20_000 {
            let n = rng.random_range(1..40usize);
            let floor = [0.0, 1e-8, 0.01][case % 3];
            let x: Vec<f64> = (0..n)
                .map(|_| match rng.random_range(0..4u8) {
                    0 => 0.0,
                    1 => 0.25,
                    2 => rng.random_range(-1.0..1.0),
                    _ => rng.random_range(0.0..3.0) * 1e-3,
                })
                .collect();
            let m = match rng.random_range(0..3u8) {
                0 => 1.0 - floor * n as f64,
                1 => 0.5,
                _ => 1e-9,
            };
            let tau = threshold(&x, floor, m, &mut scratch);
            let want = threshold_by_passes(&x, floor, m);
            assert_eq!(tau.to_bits(), want.to_bits(), "x {x:?} floor {floor} m {m}");
            let mass: f64 = x.iter().map(|v| (v - floor - tau).max(0.0)).sum();
            assert!((mass - m).abs() <= 1e-12 * (1.0 + m), "{mass} vs {m}");
        }
    }
}
