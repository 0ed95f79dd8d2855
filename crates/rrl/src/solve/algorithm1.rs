//! Algorithm 1: two-phase stochastic projected gradient descent-ascent (SPEC §7).

use std::time::Instant;

use super::{IterRecord, SolveError, Solver, Status};
use crate::ambiguity::AmbiguitySet;
use crate::eval::{gradient_mapping_theta, gradient_mapping_xi, norm, Problem, ProblemWorkspace};
use crate::sample::{self, Batch, EstimatorSettings, HorizonMode, Sampler};

/// Phase-I loop orientation (SPEC §7).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Orientation {
    /// T ascent steps on ξ, then one descent step on θ (default).
    #[default]
    XiInner,
    /// T descent steps on θ, then one ascent step on ξ.
    ThetaInner,
}

/// Centre of the Phase-II proximal term.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ProxCenter {
    /// `ξ̂ = ξ_K` throughout Phase II (default).
    #[default]
    Fixed,
    /// `ξ̂` = the kernel at the start of each Phase-II outer iteration.
    Moving,
}

/// Which iterate the solve returns.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OutputIterate {
    #[default]
    /// The last Phase-II iterate.
    Last,
    /// A uniformly random Phase-II iterate, as in the theory.
    Random,
}

/// Gradients from trajectory samples or exact (SPEC §5) in the same loop.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum GradientMode {
    #[default]
    /// The paper's trajectory-sampling estimators.
    Sampled,
    /// Exact Theorem-1 gradients.
    Exact,
}

/// Batch sizes and horizons of one sample group (SPEC §7, groups (1)-(4)).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Group {
    /// Trajectories for `λ̂` (`m_λ`) and their horizon (`H_λ`).
    pub m_lambda: usize,
    /// Horizon `H_λ` of those trajectories.
    pub h_lambda: usize,
    /// Trajectories for the gradient (`m_θ` or `m_ξ`) and their horizon.
    pub m_grad: usize,
    /// Horizon of the gradient trajectories.
    pub h_grad: usize,
}

impl Group {
    /// `m` trajectories of horizon `h` for both batches.
    pub fn uniform(m: usize, h: usize) -> Self {
        Group {
            m_lambda: m,
            h_lambda: h,
            m_grad: m,
            h_grad: h,
        }
    }
}

/// Which gradient estimator the sampled mode uses (SPEC §6).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Estimator {
    /// The paper's score-function estimators (REINFORCE/GPOMDP style), no baseline.
    #[default]
    Score,
    /// The score function less the scalar baseline `r̄ = Σ λ̂ r̂ / Σ λ̂` from the occupancy
    /// batch: unbiased for every direction tangent to the simplices (all Algorithm 1 uses),
    /// with far less variance.
    Baseline,
    /// The certainty-equivalence plug-in: the kernel `P̂` estimated from the call's own sampled
    /// transitions (both batches), then Theorem 1 at `(π, P̂)`, with a jackknife over the two
    /// batches unless `jackknife = false`. Consistent but biased; it never reads the kernel's
    /// values, only sampled transitions, `π` and `ρ`.
    ModelBased,
}

/// Settings of Algorithm 1; defaults are the paper's Appendix-A values (SPEC §7).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Algorithm1Settings {
    /// Phase-I outer iterations `K`, inner steps `T`, steps `α` (θ) and `β` (ξ).
    pub k: usize,
    /// Phase-I inner steps `T`.
    pub t: usize,
    /// Phase-I step `α` on θ.
    pub alpha: f64,
    /// Phase-I step `β` on ξ.
    pub beta: f64,
    /// Phase-II outer iterations `K'`, inner steps `T'`, steps `a` (ξ) and `b` (θ), prox weight.
    pub k2: usize,
    /// Phase-II inner steps `T'`.
    pub t2: usize,
    /// Phase-II step `a` on ξ.
    pub a: f64,
    /// Phase-II step `b` on θ.
    pub b: f64,
    /// Phase-II proximal weight `L_ξξ`.
    pub l_xixi: f64,
    /// Groups (1) θ Phase I, (2) ξ Phase I, (3) ξ Phase II, (4) θ Phase II.
    pub groups: [Group; 4],
    /// Which player moves in the inner loop.
    pub orientation: Orientation,
    /// Where Phase II's proximal term is centred.
    pub prox_center: ProxCenter,
    /// Which iterate is returned.
    pub output: OutputIterate,
    /// Steps per trajectory.
    pub horizon: HorizonMode,
    /// Sampled or exact gradients.
    pub mode: GradientMode,
    /// The sampled gradients' estimator (default `score`, the paper's).
    pub estimator: Estimator,
    /// `model-based` only: `ĝ = 2 g(P̂_{B₁∪B₂}) − ½ [g(P̂_{B₁}) + g(P̂_{B₂})]` (default) in place
    /// of `g(P̂_{B₁∪B₂})`.
    pub jackknife: bool,
    /// Weight `η` of an exponential moving average of each group's sampled gradient,
    /// `m ← (1 − η) m + η ĝ`, started at the group's first estimate; 0 (default) is none. The
    /// Phase-II proximal term is added outside it.
    pub ema: f64,
    /// Master seed of the trajectory streams; in problem files it is `[solver] seed` (shared
    /// by every algorithm), so it is not one of these settings' own keys.
    #[serde(skip)]
    pub seed: u64,
    /// Floor on `λ̂` before `∇f`, fraction of the total mass.
    pub floor: f64,
}

impl Default for Algorithm1Settings {
    fn default() -> Self {
        Algorithm1Settings {
            k: 200,
            t: 25,
            alpha: 0.002,
            beta: 0.001,
            k2: 300,
            t2: 25,
            a: 0.002,
            b: 0.002,
            l_xixi: 20.0,
            groups: [
                Group::uniform(15, 100),
                Group::uniform(15, 100),
                Group::uniform(10, 100),
                Group::uniform(10, 100),
            ],
            orientation: Orientation::XiInner,
            prox_center: ProxCenter::Fixed,
            output: OutputIterate::Last,
            horizon: HorizonMode::Truncated,
            mode: GradientMode::Sampled,
            estimator: Estimator::Score,
            jackknife: true,
            ema: 0.0,
            seed: 0,
            floor: sample::DEFAULT_FLOOR,
        }
    }
}

impl Algorithm1Settings {
    /// Checks every setting, naming the one that is wrong.
    pub fn validate(&self) -> Result<(), SolveError> {
        let bad = |field: &'static str, value: String, reason: &'static str| {
            Err(SolveError::Setting {
                field,
                value,
                reason,
            })
        };
        for (field, v) in [
            ("alpha", self.alpha),
            ("beta", self.beta),
            ("a", self.a),
            ("b", self.b),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return bad(
                    field,
                    v.to_string(),
                    "a step size must be positive and finite",
                );
            }
        }
        if !(self.l_xixi.is_finite() && self.l_xixi >= 0.0) {
            return bad(
                "l_xixi",
                self.l_xixi.to_string(),
                "must be non-negative and finite",
            );
        }
        if self.t == 0 || self.t2 == 0 {
            return bad(
                "t",
                format!("{} / {}", self.t, self.t2),
                "inner steps T and T' must be at least 1",
            );
        }
        for g in &self.groups {
            if self.mode == GradientMode::Sampled
                && (g.m_lambda == 0 || g.m_grad == 0 || g.h_lambda == 0 || g.h_grad == 0)
            {
                return bad(
                    "groups",
                    format!("{g:?}"),
                    "batch sizes and horizons must be at least 1",
                );
            }
        }
        if !(self.floor.is_finite() && self.floor >= 0.0) {
            return bad("floor", self.floor.to_string(), "must be non-negative");
        }
        if !(0.0..=1.0).contains(&self.ema) {
            return bad(
                "ema",
                self.ema.to_string(),
                "the moving-average weight must be in [0, 1] (0: none)",
            );
        }
        Ok(())
    }
}

/// What Algorithm 1 returns.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Algorithm1Result {
    /// How the run ended.
    pub status: Status,
    /// The policy parameters θ.
    pub theta: Vec<f64>,
    /// The kernel parameters ξ.
    pub xi: Vec<f64>,
    /// `π(a|s)` of the returned iterate.
    pub policy: Vec<f64>,
    /// Exact `F`, `‖G_θ‖`, `‖G_ξ‖` at the returned iterate.
    pub objective: f64,
    /// ‖G_θ‖ at the returned iterate.
    pub grad_map_theta: f64,
    /// ‖G_ξ‖ at the returned iterate.
    pub grad_map_xi: f64,
    /// Which Phase-II iteration was returned (the last, or the random draw).
    pub returned_iteration: usize,
    /// Transitions sampled.
    pub samples: u64,
    /// Seconds it ran.
    pub seconds: f64,
    /// Why the run failed (status `failed`).
    pub failure: Option<String>,
    /// Policy steps that [`INTERIOR_FLOOR`] shortened.
    pub interior_steps: usize,
}

impl Algorithm1Result {
    /// `‖(G_θ, G_ξ)‖`, the paper's stationarity measure, at the returned iterate.
    pub fn grad_map_total(&self) -> f64 {
        self.grad_map_theta.hypot(self.grad_map_xi)
    }
}

/// Algorithm 1 as a [`Solver`] for the driver loop.
pub struct Algorithm1<'a> {
    problem: &'a Problem,
    set: &'a dyn AmbiguitySet,
    s: Algorithm1Settings,
    est: EstimatorSettings,
    ws: ProblemWorkspace,
    theta: Vec<f64>,
    xi: Vec<f64>,
    xi_hat: Vec<f64>,
    phase: u32,
    k: usize,
    samples: u64,
    call: u64,
    pick: usize,
    picked: Option<(Vec<f64>, Vec<f64>, usize)>,
    last: Option<IterRecord>,
    g_theta: Vec<f64>,
    g_xi: Vec<f64>,
    /// The sampler, kept across steps: a step replaces its policy or kernel (flagged stale
    /// by the step that moved θ or ξ), and its alias tables are rebuilt only where sampled.
    sampler: Sampler<'a>,
    /// `π_θ`, current unless `policy_stale`.
    pi: Vec<f64>,
    policy_stale: bool,
    kernel_stale: bool,
    /// The kernel's values when ξ is not itself the kernel.
    kernel_buf: Vec<f64>,
    failure: Option<String>,
    interior_steps: usize,
    /// Each group's moving average of its sampled gradients (empty until its first).
    ema: [Vec<f64>; 4],
    /// The `model-based` estimator's workspace.
    model_based: sample::ModelBased,
    /// A helper thread for the halves of each step's projection, alias tables and batches,
    /// on two or more threads when the model is too small for the rayon pool (see
    /// [`crate::duo`]); results are the same without it.
    duo: Option<crate::duo::Duo>,
}

/// The smallest policy entry a direct-policy iterate keeps when the utility takes logarithms
/// of `λ(s,a)` ([`crate::utility::Utility::needs_interior_policy`]; SPEC §4: iterates stay
/// where it is defined). Far below any accuracy the method reaches; a step that
/// would go below it mixes that state's row with the uniform policy just enough.
pub const INTERIOR_FLOOR: f64 = 1e-12;

/// Kernels with fewer entries are projected on one thread even with a [`crate::duo::Duo`]:
/// the hand-off would cost about what the half saves.
const SPLIT_PROJECTION_ENTRIES: usize = 64;

/// Projects `xi` onto `set`: with a [`crate::duo::Duo`], its states in two halves at once where
/// the set can project part of a kernel (the same result).
fn project_in_halves(set: &dyn AmbiguitySet, xi: &mut [f64], duo: Option<&mut crate::duo::Duo>) {
    let p = set.pattern();
    let (ns, na) = (p.n_states(), p.n_actions());
    let Some(duo) = duo.filter(|_| p.nnz() >= SPLIT_PROJECTION_ENTRIES) else {
        return set.project(xi);
    };
    let mid = ns / 2;
    let (mut lo, mut hi) = crate::ambiguity::KernelRows::whole(xi).split_at(p.row_ptr()[mid * na]);
    let (a, b) = duo.join(
        || set.project_states(0..mid, &mut lo),
        || set.project_states(mid..ns, &mut hi),
    );
    if !(a && b) {
        set.project(xi);
    }
}

/// The kernel's values at `ξ`: `ξ` itself for the direct parameterization, else written into
/// `buf`.
fn kernel_at<'b>(problem: &Problem, xi: &'b [f64], buf: &'b mut Vec<f64>) -> &'b [f64] {
    match problem.kernel.direct_values(xi) {
        Some(v) => v,
        None => {
            buf.resize(problem.kernel.pattern().nnz(), 0.0);
            problem.kernel.kernel_values(xi, buf);
            buf
        }
    }
}

impl<'a> Algorithm1<'a> {
    /// Starts from `θ_0 = theta0` and `ξ_0 = xi0` (projected onto Θ and Ξ).
    pub fn new(
        problem: &'a Problem,
        set: &'a dyn AmbiguitySet,
        settings: Algorithm1Settings,
        theta0: Vec<f64>,
        xi0: Vec<f64>,
    ) -> Result<Self, SolveError> {
        settings.validate()?;
        let np = problem.policy.n_params();
        let nk = problem.kernel.n_params();
        if theta0.len() != np || xi0.len() != nk {
            return Err(SolveError::Setting {
                field: "start",
                value: format!("θ has {} entries, ξ {}", theta0.len(), xi0.len()),
                reason: "the start point does not match the parameterizations",
            });
        }
        let est = EstimatorSettings {
            gamma: problem.gamma,
            horizon_mode: settings.horizon,
            scale: problem.settings.occupancy.scale(problem.gamma),
            floor: settings.floor,
        };
        // The random output iterate is drawn up front from its own stream.
        let pick = {
            use rand::Rng;
            let mut rng = sample::stream(settings.seed, u64::MAX, 0);
            ((rng.next_u64() as u128 * settings.k2.max(1) as u128) >> 64) as usize + 1
        };
        let mut theta = theta0;
        let mut xi = xi0;
        problem.policy.project(&mut theta);
        if problem.utility.needs_interior_policy() {
            problem.policy.keep_interior(&mut theta, INTERIOR_FLOOR);
        }
        set.project(&mut xi);
        let pi = problem.policy_of(&theta);
        let mut kernel_buf = Vec::new();
        let values = kernel_at(problem, &xi, &mut kernel_buf);
        let mut sampler = Sampler::new(problem.kernel.pattern(), values, &pi, &problem.initial);
        // The utility's costs on transitions over the kernel's pattern (sampled steps pay them).
        if let Some(tc) = problem.utility.transition_cost() {
            sampler = sampler.with_transition_cost(&tc.on_pattern(problem.kernel.pattern()));
        }
        Ok(Algorithm1 {
            problem,
            set,
            est,
            ws: problem.workspace(),
            xi_hat: xi.clone(),
            theta,
            xi,
            phase: if settings.k == 0 { 2 } else { 1 },
            k: 0,
            samples: 0,
            call: 0,
            pick,
            picked: None,
            last: None,
            g_theta: vec![0.0; np],
            g_xi: vec![0.0; nk],
            s: settings,
            sampler,
            pi,
            policy_stale: false,
            kernel_stale: false,
            kernel_buf,
            failure: None,
            interior_steps: 0,
            ema: Default::default(),
            model_based: Default::default(),
            duo: (rayon::current_num_threads() > 1 && sample::small_model(set.pattern()))
                .then(crate::duo::Duo::new)
                .flatten(),
        })
    }

    /// Exact metrics at the current iterate, with the current phase's step sizes.
    fn record(&mut self, clock: &Instant) -> Result<IterRecord, SolveError> {
        let f = self.problem.gradients_into(
            &mut self.ws,
            &self.theta,
            &self.xi,
            &mut self.g_theta,
            &mut self.g_xi,
        )?;
        let (step_theta, step_xi) = if self.phase == 1 {
            (self.s.alpha, self.s.beta)
        } else {
            (self.s.b, self.s.a)
        };
        let gt = norm(&gradient_mapping_theta(
            self.problem.policy.as_ref(),
            &self.theta,
            &self.g_theta,
            step_theta,
        ));
        let gx = norm(&gradient_mapping_xi(
            self.set, &self.xi, &self.g_xi, step_xi,
        ));
        let rec = IterRecord {
            phase: self.phase,
            iteration: self.k,
            objective: f,
            grad_map_theta: gt,
            grad_map_xi: gx,
            residual: None,
            samples: self.samples,
            seconds: clock.elapsed().as_secs_f64(),
        };
        self.last = Some(rec.clone());
        Ok(rec)
    }

    /// A gradient estimate at (θ, ξ): `theta_side` chooses ∇_θ (else ∇_ξ); `group` 0..4.
    fn gradient(&mut self, theta_side: bool, group: usize) -> Result<Vec<f64>, SolveError> {
        let p = self.problem;
        if self.s.mode == GradientMode::Exact {
            p.gradients_into(
                &mut self.ws,
                &self.theta,
                &self.xi,
                &mut self.g_theta,
                &mut self.g_xi,
            )?;
            return Ok(if theta_side {
                self.g_theta.clone()
            } else {
                self.g_xi.clone()
            });
        }
        let g = self.s.groups[group];
        let shape = p.shape();
        if self.policy_stale {
            p.policy.policy(&self.theta, &mut self.pi);
            self.sampler.set_policy(&self.pi);
            self.policy_stale = false;
        }
        if self.kernel_stale {
            self.sampler
                .set_kernel(kernel_at(p, &self.xi, &mut self.kernel_buf));
            self.kernel_stale = false;
        }
        let seed = self.s.seed;
        let call = self.call;
        self.call += 2;
        let b1 = Batch {
            trajectories: g.m_lambda,
            horizon: g.h_lambda,
        };
        let b2 = Batch {
            trajectories: g.m_grad,
            horizon: g.h_grad,
        };
        let calls = [(call, b1), (call + 1, b2)];
        let duo =
            (self.duo.as_mut()).filter(|_| sample::small_batch(b1) && sample::small_batch(b2));
        // `r̂` at the occupancy batch's `λ̂`, and the baseline the estimator subtracts.
        let (est, estimator, utility) = (&self.est, self.s.estimator, p.utility.as_ref());
        let cost = |lam: &[f64]| {
            let mut r_hat = vec![0.0; shape.len()];
            sample::pseudo_cost_estimate(utility, shape, lam, est, &mut r_hat)?;
            let baseline = match estimator {
                Estimator::Baseline => sample::scalar_baseline(lam, &r_hat),
                _ => 0.0,
            };
            Ok::<_, SolveError>((r_hat, baseline))
        };
        let mut grad = if estimator == Estimator::ModelBased {
            if let Some(duo) = duo {
                self.sampler.predraw(duo, seed, est, calls);
            }
            let (c1, n1) = sample::transition_counts(&mut self.sampler, seed, call, b1, &self.est);
            let (c2, n2) =
                sample::transition_counts(&mut self.sampler, seed, call + 1, b2, &self.est);
            self.samples += n1 + n2;
            let (gt, gx) = self.model_based.estimate(
                p,
                &mut self.ws,
                &self.theta,
                &self.xi,
                &c1,
                &c2,
                self.s.jackknife,
                self.s.floor,
            )?;
            if theta_side {
                gt
            } else {
                gx
            }
        } else if let Some(duo) = duo {
            // Both batches at once, one on each thread (the same bits as below).
            let score = if theta_side {
                sample::ScoreOf::Policy {
                    policy: p.policy.as_ref(),
                    theta: &self.theta,
                    pi: &self.pi,
                }
            } else {
                sample::ScoreOf::Kernel {
                    kernel: p.kernel.as_ref(),
                    xi: &self.xi,
                }
            };
            let ((lam, n1), (grad, n2)) = sample::two_sided_gradient(
                &mut self.sampler,
                duo,
                seed,
                est,
                calls,
                shape,
                cost,
                score,
            )?;
            self.sampler.recycle(lam);
            self.samples += n1 + n2;
            grad
        } else {
            let (sampler, pi) = (&mut self.sampler, &self.pi);
            let (lam, n1) = sample::occupancy_estimate(sampler, seed, call, b1, est, shape);
            let (r_hat, baseline) = cost(&lam)?;
            sampler.recycle(lam);
            let (grad, n2) = if theta_side {
                sample::policy_gradient_estimate(
                    sampler,
                    seed,
                    call + 1,
                    b2,
                    &self.est,
                    p.policy.as_ref(),
                    &self.theta,
                    pi,
                    &r_hat,
                    baseline,
                )
            } else {
                sample::kernel_gradient_estimate(
                    sampler,
                    seed,
                    call + 1,
                    b2,
                    &self.est,
                    p.kernel.as_ref(),
                    &self.xi,
                    &r_hat,
                    baseline,
                    shape.n_actions,
                )
            };
            self.samples += n1 + n2;
            grad
        };
        let eta = self.s.ema;
        if eta > 0.0 {
            let m = &mut self.ema[group];
            if m.is_empty() {
                m.clone_from(&grad);
            } else {
                for (mi, gi) in m.iter_mut().zip(&grad) {
                    *mi = (1.0 - eta) * *mi + eta * gi;
                }
                grad.clone_from(m);
            }
        }
        Ok(grad)
    }

    fn theta_step(&mut self, step: f64, group: usize) -> Result<(), SolveError> {
        let g = self.gradient(true, group)?;
        for (t, gi) in self.theta.iter_mut().zip(&g) {
            *t -= step * gi;
        }
        self.sampler.recycle(g);
        self.problem.policy.project(&mut self.theta);
        if self.problem.utility.needs_interior_policy()
            && self
                .problem
                .policy
                .keep_interior(&mut self.theta, INTERIOR_FLOOR)
        {
            self.interior_steps += 1;
        }
        self.policy_stale = true;
        Ok(())
    }

    fn xi_step(&mut self, step: f64, group: usize, prox: Option<f64>) -> Result<(), SolveError> {
        let g = self.gradient(false, group)?;
        for ((x, gi), h) in self.xi.iter_mut().zip(&g).zip(&self.xi_hat) {
            let pull = prox.map_or(0.0, |l| 2.0 * l * (*x - h));
            *x += step * (gi - pull);
        }
        self.sampler.recycle(g);
        project_in_halves(self.set, &mut self.xi, self.duo.as_mut());
        self.kernel_stale = true;
        Ok(())
    }
}

impl Solver for Algorithm1<'_> {
    type Output = Algorithm1Result;

    fn init(&mut self, clock: &Instant) -> Result<IterRecord, SolveError> {
        self.record(clock)
    }

    fn next_iter(&mut self, clock: &Instant) -> Result<IterRecord, SolveError> {
        Ok(self.step(clock, true)?.expect("asked for its record"))
    }

    /// Skips the exact metrics unless asked for them, or the iteration ends Phase I.
    fn step(&mut self, clock: &Instant, record: bool) -> Result<Option<IterRecord>, SolveError> {
        let s = self.s.clone();
        if self.phase == 1 {
            match s.orientation {
                Orientation::XiInner => {
                    for _ in 0..s.t {
                        self.xi_step(s.beta, 1, None)?;
                    }
                    self.theta_step(s.alpha, 0)?;
                }
                Orientation::ThetaInner => {
                    for _ in 0..s.t {
                        self.theta_step(s.alpha, 0)?;
                    }
                    self.xi_step(s.beta, 1, None)?;
                }
            }
            self.k += 1;
            let rec = if record || self.k == s.k {
                Some(self.record(clock)?)
            } else {
                None
            };
            if self.k == s.k {
                // Phase switch: ξ̂ = ξ_K, θ'_0 = θ_K.
                self.phase = 2;
                self.k = 0;
                self.xi_hat.clone_from(&self.xi);
            }
            return Ok(rec);
        }
        if s.prox_center == ProxCenter::Moving {
            self.xi_hat.clone_from(&self.xi);
        }
        for _ in 0..s.t2 {
            self.xi_step(s.a, 2, Some(s.l_xixi))?;
        }
        self.theta_step(s.b, 3)?;
        self.k += 1;
        if self.k == self.pick {
            self.picked = Some((self.theta.clone(), self.xi.clone(), self.k));
        }
        if record {
            self.record(clock).map(Some)
        } else {
            Ok(None)
        }
    }

    fn record_now(&mut self, clock: &Instant) -> Result<Option<IterRecord>, SolveError> {
        self.record(clock).map(Some)
    }

    fn samples(&self) -> u64 {
        self.samples
    }
    fn terminate(&self) -> Option<Status> {
        let done = (self.phase == 2 && self.k >= self.s.k2)
            || (self.phase == 1 && self.s.k == 0 && self.s.k2 == 0);
        done.then_some(Status::Finished)
    }

    fn planned_records(&self) -> usize {
        1 + self.s.k + self.s.k2
    }

    fn finish(mut self, status: Status, seconds: f64) -> Algorithm1Result {
        let clock = Instant::now();
        let mut returned_iteration = self.k;
        if self.s.output == OutputIterate::Random {
            if let Some((t, x, k)) = self.picked.take() {
                self.theta = t;
                self.xi = x;
                returned_iteration = k;
            }
        }
        let rec = match self.record(&clock) {
            Ok(r) => r,
            Err(_) => self.last.clone().expect("init recorded"),
        };
        Algorithm1Result {
            status,
            policy: self.problem.policy_of(&self.theta),
            theta: self.theta,
            xi: self.xi,
            objective: rec.objective,
            grad_map_theta: rec.grad_map_theta,
            grad_map_xi: rec.grad_map_xi,
            returned_iteration,
            samples: self.samples,
            seconds,
            failure: self.failure,
            interior_steps: self.interior_steps,
        }
    }

    fn fail(&mut self, error: &SolveError) {
        self.failure = Some(error.to_string());
    }
}
