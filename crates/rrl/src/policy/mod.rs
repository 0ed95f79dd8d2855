//! Policy parameterizations (SPEC §2): `direct`, `softmax`, `log-linear`.
//!
//! Each takes an optional availability mask (SPEC §1: a state may offer a subset of the
//! actions): unavailable actions get probability 0 in every policy of the class.

pub use crate::model::ActionMask;
use crate::utility::Shape;

/// A differentiable policy `π_θ(a|s)` over a parameter set `Θ` with a Euclidean projection.
pub trait PolicyParameterization: Send + Sync {
    /// The name used in files and messages.
    fn name(&self) -> &'static str;
    /// The shape `(S, A)`.
    fn shape(&self) -> Shape;
    /// Length of `θ`.
    fn n_params(&self) -> usize;
    /// Writes `π(a|s)` (layout `[s * n_actions + a]`).
    fn policy(&self, theta: &[f64], pi: &mut [f64]);
    /// Euclidean projection onto `Θ`, in place.
    fn project(&self, theta: &mut [f64]);
    /// `θ` of the uniform policy.
    fn uniform(&self) -> Vec<f64>;
    /// Exact gradient (SPEC §5) from `λ(s,a) = d(s)π(a|s)`, `d`, `Q^r` and `V^r`.
    fn gradient(&self, theta: &[f64], pi: &[f64], grad: GradientInputs<'_>, out: &mut [f64]);
    /// `out += w ∇_θ log π_θ(a|s)`.
    fn add_score(&self, theta: &[f64], pi: &[f64], s: usize, a: usize, w: f64, out: &mut [f64]);
    /// [`Self::add_score`] for each sampled step `steps[j]`'s state and action with weight
    /// `w[j]`, in order: the same sums, in one call.
    fn add_action_scores(
        &self,
        theta: &[f64],
        pi: &[f64],
        steps: &[crate::sample::Step],
        w: &[f64],
        out: &mut [f64],
    ) {
        for (st, &wj) in steps.iter().zip(w) {
            self.add_score(theta, pi, st.state as usize, st.action as usize, wj, out);
        }
    }
    /// The actions each state offers.
    fn mask(&self) -> &ActionMask;
    /// The floor on `π` that `Θ` imposes (direct policies), 0 otherwise.
    fn floor(&self) -> f64 {
        0.0
    }
    /// Moves `θ` strictly inside `Θ` where some offered action's probability is below
    /// `floor` (by mixing that state's row with the uniform policy, just enough); returns
    /// whether it moved. Only direct policies can reach the boundary; the others never do.
    fn keep_interior(&self, _theta: &mut [f64], _floor: f64) -> bool {
        false
    }
    /// `π_θ` as a new vector.
    fn policy_of_theta(&self, theta: &[f64]) -> Vec<f64> {
        let mut pi = vec![0.0; self.shape().len()];
        self.policy(theta, &mut pi);
        pi
    }
    /// A parameter `θ` whose policy is `π` (or the closest the class has); `None` for a class
    /// that cannot take a policy as its start (log-linear).
    fn theta_of(&self, _pi: &[f64]) -> Option<Vec<f64>> {
        None
    }
}

/// The pieces of an exact evaluation that policy gradients need.
#[derive(Clone, Copy)]
pub struct GradientInputs<'a> {
    /// The occupancy λ[s·A + a].
    pub occupancy: &'a [f64],
    /// State occupancy `d[s]`.
    pub state_occupancy: &'a [f64],
    /// Action values `q[s·A + a]`.
    pub q: &'a [f64],
    /// Values `v[s]`.
    pub v: &'a [f64],
}

/// `θ_{s,a} = π(a|s)`, `Θ = Π_s Δ(A)` with an optional floor `π ≥ floor`.
#[derive(Clone, Debug)]
pub struct Direct {
    shape: Shape,
    floor: f64,
    mask: ActionMask,
}

impl Direct {
    /// Direct policies on `shape` with every offered action at least `floor`.
    pub fn new(shape: Shape, floor: f64) -> Self {
        assert!(
            floor >= 0.0 && floor * shape.n_actions as f64 <= 1.0,
            "the policy floor {floor} times {} actions exceeds 1",
            shape.n_actions
        );
        Direct {
            shape,
            floor,
            mask: ActionMask::default(),
        }
    }
    /// The same class on the offered actions only (the floor applies to those).
    pub fn masked(mut self, mask: ActionMask) -> Self {
        self.mask = mask;
        self
    }
}

impl PolicyParameterization for Direct {
    fn name(&self) -> &'static str {
        "direct"
    }
    fn shape(&self) -> Shape {
        self.shape
    }
    fn n_params(&self) -> usize {
        self.shape.len()
    }
    fn policy(&self, theta: &[f64], pi: &mut [f64]) {
        pi.copy_from_slice(theta);
        if !self.mask.is_full() {
            for (i, p) in pi.iter_mut().enumerate() {
                if !self.mask.allows(i) {
                    *p = 0.0;
                }
            }
        }
    }
    fn project(&self, theta: &mut [f64]) {
        let na = self.shape.n_actions;
        let mut scratch = Vec::with_capacity(na);
        if self.mask.is_full() {
            for row in theta.chunks_mut(na) {
                crate::ambiguity::simplex::project_floor(row, self.floor, 1.0, &mut scratch);
            }
            return;
        }
        let mut sub = Vec::with_capacity(na);
        for (s, row) in theta.chunks_mut(na).enumerate() {
            sub.clear();
            sub.extend(
                (0..na)
                    .filter(|&a| self.mask.allows(s * na + a))
                    .map(|a| row[a]),
            );
            let floor = self.floor.min(1.0 / sub.len().max(1) as f64);
            crate::ambiguity::simplex::project_floor(&mut sub, floor, 1.0, &mut scratch);
            let mut it = sub.iter();
            for (a, x) in row.iter_mut().enumerate() {
                *x = if self.mask.allows(s * na + a) {
                    *it.next().expect("one value per offered action")
                } else {
                    0.0
                };
            }
        }
    }
    fn uniform(&self) -> Vec<f64> {
        self.mask.uniform(self.shape)
    }
    fn gradient(&self, _theta: &[f64], _pi: &[f64], g: GradientInputs<'_>, out: &mut [f64]) {
        let na = self.shape.n_actions;
        for (i, o) in out.iter_mut().enumerate() {
            *o = if self.mask.allows(i) {
                g.state_occupancy[i / na] * g.q[i]
            } else {
                0.0
            };
        }
    }
    fn add_score(&self, theta: &[f64], _pi: &[f64], s: usize, a: usize, w: f64, out: &mut [f64]) {
        let i = s * self.shape.n_actions + a;
        out[i] += w / theta[i];
    }
    fn add_action_scores(
        &self,
        theta: &[f64],
        _pi: &[f64],
        steps: &[crate::sample::Step],
        w: &[f64],
        out: &mut [f64],
    ) {
        let na = self.shape.n_actions;
        for (st, &wj) in steps.iter().zip(w) {
            let i = st.state as usize * na + st.action as usize;
            out[i] += wj / theta[i];
        }
    }
    fn mask(&self) -> &ActionMask {
        &self.mask
    }
    fn floor(&self) -> f64 {
        self.floor
    }
    fn theta_of(&self, pi: &[f64]) -> Option<Vec<f64>> {
        let mut theta = pi.to_vec();
        self.project(&mut theta);
        Some(theta)
    }
    fn keep_interior(&self, theta: &mut [f64], floor: f64) -> bool {
        let na = self.shape.n_actions;
        let mut moved = false;
        for (s, row) in theta.chunks_mut(na).enumerate() {
            let ok = |a: usize| self.mask.allows(s * na + a);
            let n = self.mask.count(s, na);
            let low = (0..na)
                .filter(|&a| ok(a))
                .map(|a| row[a])
                .fold(f64::INFINITY, f64::min);
            let u = 1.0 / n.max(1) as f64;
            if n < 2 || low >= floor || floor >= u {
                continue;
            }
            // (1 − t) low + t u = floor.
            let t = (floor - low) / (u - low);
            for (a, x) in row.iter_mut().enumerate() {
                if ok(a) {
                    *x = (1.0 - t) * *x + t * u;
                }
            }
            moved = true;
        }
        moved
    }
}

/// `π(a|s) ∝ exp(θ_{s,a})`, `Θ = [−R, R]^{S×A}`.
#[derive(Clone, Debug)]
pub struct Softmax {
    shape: Shape,
    bound: f64,
    mask: ActionMask,
}

impl Softmax {
    /// Softmax policies on `shape` with `|θ| ≤ bound`.
    pub fn new(shape: Shape, bound: f64) -> Self {
        assert!(bound > 0.0, "the softmax bound must be positive");
        Softmax {
            shape,
            bound,
            mask: ActionMask::default(),
        }
    }
    /// The same class on the offered actions only (a masked softmax).
    pub fn masked(mut self, mask: ActionMask) -> Self {
        self.mask = mask;
        self
    }
}

/// Row-wise softmax over the offered actions (the others get 0).
fn softmax_rows(logits: &[f64], pi: &mut [f64], na: usize, mask: &ActionMask) {
    for (s, (l, p)) in logits.chunks(na).zip(pi.chunks_mut(na)).enumerate() {
        let ok = |a: usize| mask.allows(s * na + a);
        let m = (0..na)
            .filter(|&a| ok(a))
            .map(|a| l[a])
            .fold(f64::NEG_INFINITY, f64::max);
        let mut z = 0.0;
        for (a, (pi, li)) in p.iter_mut().zip(l).enumerate() {
            *pi = if ok(a) { (li - m).exp() } else { 0.0 };
            z += *pi;
        }
        p.iter_mut().for_each(|x| *x /= z);
    }
}

impl PolicyParameterization for Softmax {
    fn name(&self) -> &'static str {
        "softmax"
    }
    fn shape(&self) -> Shape {
        self.shape
    }
    fn n_params(&self) -> usize {
        self.shape.len()
    }
    fn policy(&self, theta: &[f64], pi: &mut [f64]) {
        softmax_rows(theta, pi, self.shape.n_actions, &self.mask);
    }
    fn project(&self, theta: &mut [f64]) {
        theta
            .iter_mut()
            .for_each(|t| *t = t.clamp(-self.bound, self.bound));
    }
    fn uniform(&self) -> Vec<f64> {
        vec![0.0; self.shape.len()]
    }
    fn gradient(&self, _theta: &[f64], _pi: &[f64], g: GradientInputs<'_>, out: &mut [f64]) {
        let na = self.shape.n_actions;
        for (i, o) in out.iter_mut().enumerate() {
            *o = g.occupancy[i] * (g.q[i] - g.v[i / na]);
        }
    }
    fn add_score(&self, _theta: &[f64], pi: &[f64], s: usize, a: usize, w: f64, out: &mut [f64]) {
        let na = self.shape.n_actions;
        for b in 0..na {
            out[s * na + b] -= w * pi[s * na + b];
        }
        out[s * na + a] += w;
    }
    fn theta_of(&self, pi: &[f64]) -> Option<Vec<f64>> {
        // Logits within the box: entries below e^{−2R} of the largest are clamped.
        let na = self.shape.n_actions;
        let mut theta = vec![-self.bound; pi.len()];
        for (s, row) in pi.chunks(na).enumerate() {
            let top = row.iter().copied().fold(0.0f64, f64::max);
            for (a, &p) in row.iter().enumerate() {
                if p > 0.0 && top > 0.0 {
                    theta[s * na + a] = (self.bound + (p / top).ln()).max(-self.bound);
                }
            }
        }
        Some(theta)
    }
    fn mask(&self) -> &ActionMask {
        &self.mask
    }
}

/// `π(a|s) ∝ exp(θ·φ(s,a))` with user features `φ`, `Θ = [−R, R]^d`.
#[derive(Clone, Debug)]
pub struct LogLinear {
    shape: Shape,
    dim: usize,
    /// `features[(s * n_actions + a) * dim + j]`.
    features: Vec<f64>,
    bound: f64,
    mask: ActionMask,
}

impl LogLinear {
    /// Log-linear policies with features `φ[(s·A + a)·dim + d]` and `|θ| ≤ bound`.
    pub fn new(shape: Shape, dim: usize, features: Vec<f64>, bound: f64) -> Self {
        assert_eq!(
            features.len(),
            shape.len() * dim,
            "features must be [s][a][dim]"
        );
        assert!(bound > 0.0, "the log-linear bound must be positive");
        LogLinear {
            shape,
            dim,
            features,
            bound,
            mask: ActionMask::default(),
        }
    }
    /// The same class on the offered actions only (a masked softmax).
    pub fn masked(mut self, mask: ActionMask) -> Self {
        self.mask = mask;
        self
    }
    fn phi(&self, i: usize) -> &[f64] {
        &self.features[i * self.dim..(i + 1) * self.dim]
    }
}

impl PolicyParameterization for LogLinear {
    fn name(&self) -> &'static str {
        "log-linear"
    }
    fn shape(&self) -> Shape {
        self.shape
    }
    fn n_params(&self) -> usize {
        self.dim
    }
    fn policy(&self, theta: &[f64], pi: &mut [f64]) {
        let logits: Vec<f64> = (0..self.shape.len())
            .map(|i| self.phi(i).iter().zip(theta).map(|(f, t)| f * t).sum())
            .collect();
        softmax_rows(&logits, pi, self.shape.n_actions, &self.mask);
    }
    fn project(&self, theta: &mut [f64]) {
        theta
            .iter_mut()
            .for_each(|t| *t = t.clamp(-self.bound, self.bound));
    }
    fn uniform(&self) -> Vec<f64> {
        vec![0.0; self.dim]
    }
    fn gradient(&self, _theta: &[f64], _pi: &[f64], g: GradientInputs<'_>, out: &mut [f64]) {
        out.fill(0.0);
        let na = self.shape.n_actions;
        for i in 0..self.shape.len() {
            let w = g.occupancy[i] * (g.q[i] - g.v[i / na]);
            for (o, f) in out.iter_mut().zip(self.phi(i)) {
                *o += w * f;
            }
        }
    }
    fn add_score(&self, _theta: &[f64], pi: &[f64], s: usize, a: usize, w: f64, out: &mut [f64]) {
        let na = self.shape.n_actions;
        for (o, f) in out.iter_mut().zip(self.phi(s * na + a)) {
            *o += w * f;
        }
        for b in 0..na {
            let wb = w * pi[s * na + b];
            for (o, f) in out.iter_mut().zip(self.phi(s * na + b)) {
                *o -= wb * f;
            }
        }
    }
    fn mask(&self) -> &ActionMask {
        &self.mask
    }
}
