//! Kernel parameterizations (SPEC §2): `direct` and `mixture`.

use std::sync::Arc;

use crate::model::{Kernel, Pattern};
use crate::sample::Step;

/// A differentiable kernel `p_ξ(s'|s,a)` over a fixed pattern.
pub trait KernelParameterization: Send + Sync {
    /// The name used in files and messages.
    fn name(&self) -> &'static str;
    /// The pattern (next states of each pair).
    fn pattern(&self) -> &Arc<Pattern>;
    /// Length of `ξ`.
    fn n_params(&self) -> usize;
    /// Writes the kernel values of `ξ` (over [`Self::pattern`]) into `out`.
    fn kernel_values(&self, xi: &[f64], out: &mut [f64]);
    /// The kernel of `ξ`.
    fn kernel(&self, xi: &[f64]) -> Kernel {
        let mut v = vec![0.0; self.pattern().nnz()];
        self.kernel_values(xi, &mut v);
        Kernel::new(self.pattern().clone(), v)
    }
    /// Exact gradient (SPEC §5) from the entrywise direct gradient `γ λ(s,a) V^r(s')` over the
    /// pattern (`direct[k]`).
    fn gradient(&self, xi: &[f64], direct: &[f64], out: &mut [f64]);
    /// `out += w ∇_ξ log p_ξ(s'|s,a)` for pattern entry `k`.
    fn add_score(&self, xi: &[f64], k: usize, w: f64, out: &mut [f64]);
    /// [`Self::add_score`] for each sampled step `steps[j]`'s transition (its pattern entry)
    /// with weight `w[j]`, in order: the same sums, in one call.
    fn add_transition_scores(&self, xi: &[f64], steps: &[Step], w: &[f64], out: &mut [f64]) {
        for (st, &wj) in steps.iter().zip(w) {
            self.add_score(xi, st.entry as usize, wj, out);
        }
    }
    /// For the direct parameterization, `ξ` is the kernel: its values, without a copy.
    fn direct_values<'a>(&self, _xi: &'a [f64]) -> Option<&'a [f64]> {
        None
    }
}

/// `ξ_{s,a,s'} = p(s'|s,a)` over a pattern (the support rule decides which).
#[derive(Clone, Debug)]
pub struct DirectKernel {
    pattern: Arc<Pattern>,
}

impl DirectKernel {
    /// Direct parameters `ξ = p` over `pattern`.
    pub fn new(pattern: Arc<Pattern>) -> Self {
        DirectKernel { pattern }
    }
}

impl KernelParameterization for DirectKernel {
    fn name(&self) -> &'static str {
        "direct"
    }
    fn pattern(&self) -> &Arc<Pattern> {
        &self.pattern
    }
    fn n_params(&self) -> usize {
        self.pattern.nnz()
    }
    fn kernel_values(&self, xi: &[f64], out: &mut [f64]) {
        out.copy_from_slice(xi);
    }
    fn gradient(&self, _xi: &[f64], direct: &[f64], out: &mut [f64]) {
        out.copy_from_slice(direct);
    }
    fn add_score(&self, xi: &[f64], k: usize, w: f64, out: &mut [f64]) {
        out[k] += w / xi[k];
    }
    fn add_transition_scores(&self, xi: &[f64], steps: &[Step], w: &[f64], out: &mut [f64]) {
        for (st, &wj) in steps.iter().zip(w) {
            let k = st.entry as usize;
            out[k] += wj / xi[k];
        }
    }
    fn direct_values<'a>(&self, xi: &'a [f64]) -> Option<&'a [f64]> {
        Some(xi)
    }
}

/// `p = Σ_i ξ_i P_i` over user basis kernels, `ξ ∈ Δ`.
#[derive(Clone, Debug)]
pub struct Mixture {
    pattern: Arc<Pattern>,
    /// Basis kernel values over the union pattern, `bases[i][k]`.
    bases: Vec<Vec<f64>>,
}

impl Mixture {
    /// Bases must share the number of states and actions; their union becomes the pattern.
    pub fn new(bases: &[Kernel]) -> Self {
        assert!(
            !bases.is_empty(),
            "a mixture needs at least one basis kernel"
        );
        let p0 = bases[0].pattern();
        let (ns, na) = (p0.n_states(), p0.n_actions());
        let mut row_ptr = vec![0];
        let mut cols: Vec<u32> = Vec::new();
        for s in 0..ns {
            for a in 0..na {
                let mut row: Vec<u32> = bases
                    .iter()
                    .flat_map(|b| b.pattern().cols()[b.pattern().row(s, a)].iter().copied())
                    .collect();
                row.sort_unstable();
                row.dedup();
                cols.extend(row);
                row_ptr.push(cols.len());
            }
        }
        let pattern = Arc::new(Pattern::new(ns, na, row_ptr, cols));
        let bases = bases
            .iter()
            .map(|b| b.on_pattern(pattern.clone()).values().to_vec())
            .collect();
        Mixture { pattern, bases }
    }
}

impl KernelParameterization for Mixture {
    fn name(&self) -> &'static str {
        "mixture"
    }
    fn pattern(&self) -> &Arc<Pattern> {
        &self.pattern
    }
    fn n_params(&self) -> usize {
        self.bases.len()
    }
    fn kernel_values(&self, xi: &[f64], out: &mut [f64]) {
        out.fill(0.0);
        for (w, b) in xi.iter().zip(&self.bases) {
            for (o, v) in out.iter_mut().zip(b) {
                *o += w * v;
            }
        }
    }
    fn gradient(&self, _xi: &[f64], direct: &[f64], out: &mut [f64]) {
        for (o, b) in out.iter_mut().zip(&self.bases) {
            *o = b.iter().zip(direct).map(|(x, y)| x * y).sum();
        }
    }
    fn add_score(&self, xi: &[f64], k: usize, w: f64, out: &mut [f64]) {
        let p: f64 = xi.iter().zip(&self.bases).map(|(x, b)| x * b[k]).sum();
        for (o, b) in out.iter_mut().zip(&self.bases) {
            *o += w * b[k] / p;
        }
    }
}
