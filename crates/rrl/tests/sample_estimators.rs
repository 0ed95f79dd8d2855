//! The estimators of SPEC §6 are unbiased: the mean of many independent batches agrees with the
//! exact values of SPEC §5 within 4 standard errors.

use std::sync::Arc;

use rrl::eval::{EvalSettings, Problem};
use rrl::kernel::DirectKernel;
use rrl::model::{MdpBuilder, Sense};
use rrl::policy::Direct;
use rrl::policy::{PolicyParameterization, Softmax};
use rrl::preset::PaperAppendixA;
use rrl::sample::{self, Batch, EstimatorSettings, HorizonMode, Sampler};
use rrl::utility::{Linear, OnTransitions, StateEntropy, Sum, Utility};

struct Stats {
    sum: Vec<f64>,
    sq: Vec<f64>,
    n: usize,
}

impl Stats {
    fn new(d: usize) -> Self {
        Stats {
            sum: vec![0.0; d],
            sq: vec![0.0; d],
            n: 0,
        }
    }
    fn push(&mut self, x: &[f64]) {
        for ((s, q), v) in self.sum.iter_mut().zip(&mut self.sq).zip(x) {
            *s += v;
            *q += v * v;
        }
        self.n += 1;
    }
    /// Largest |mean − exact| in units of the standard error (entries with zero variance must match).
    fn worst_z(&self, exact: &[f64]) -> f64 {
        let n = self.n as f64;
        let mut worst: f64 = 0.0;
        for ((s, q), e) in self.sum.iter().zip(&self.sq).zip(exact) {
            let mean = s / n;
            let var = (q / n - mean * mean).max(0.0) * n / (n - 1.0);
            let se = (var / n).sqrt();
            let z = if se > 0.0 {
                (mean - e).abs() / se
            } else if (mean - e).abs() < 1e-12 {
                0.0
            } else {
                f64::INFINITY
            };
            worst = worst.max(z);
        }
        worst
    }
}

/// Theorem 1 at (θ, ξ): the workspace (its evaluator holds the evaluation), `∇_θ F`, `∇_ξ F`.
fn exact_gradients(
    problem: &Problem,
    theta: &[f64],
    xi: &[f64],
) -> (rrl::eval::ProblemWorkspace, Vec<f64>, Vec<f64>) {
    let mut ws = problem.workspace();
    let mut gt = vec![0.0; problem.policy.n_params()];
    let mut gx = vec![0.0; problem.kernel.n_params()];
    problem
        .gradients_into(&mut ws, theta, xi, &mut gt, &mut gx)
        .unwrap();
    (ws, gt, gx)
}

fn check(problem: &Problem, theta: &[f64], xi: &[f64], mode: HorizonMode, tag: &str) {
    let shape = problem.shape();
    let (ws, gt, gx) = exact_gradients(problem, theta, xi);
    let e = ws.evaluator.last().clone();
    let pi = problem.policy_of(theta);
    let kernel = problem.kernel.kernel(xi);
    let mut sampler = Sampler::new(kernel.pattern(), kernel.values(), &pi, &problem.initial);
    // Costs on transitions: each sampled step pays its own, so the estimators get ∇f without
    // the expected part c_ξ.
    let mut r = e.pseudo_cost.clone();
    if !e.entry_cost.is_empty() {
        sampler = sampler.with_transition_cost(&e.entry_cost);
        for (ri, c) in r.iter_mut().zip(&e.expected_cost) {
            *ri -= c;
        }
    }
    let est = EstimatorSettings {
        gamma: problem.gamma,
        horizon_mode: mode,
        scale: 1.0,
        floor: 0.0,
    };
    // Truncated at H = 400: bias γ^400 ≈ 1e-9, far below the standard errors.
    let b = Batch {
        trajectories: 64,
        horizon: 400,
    };
    let reps = 300;
    let (mut sl, mut st, mut sx) = (
        Stats::new(shape.len()),
        Stats::new(gt.len()),
        Stats::new(gx.len()),
    );
    for rep in 0..reps {
        let call = 3 * rep as u64;
        sl.push(&sample::occupancy_estimate(&mut sampler, 11, call, b, &est, shape).0);
        // The gradient estimators are checked with the exact pseudo-cost r = ∇f(λ).
        st.push(
            &sample::policy_gradient_estimate(
                &mut sampler,
                11,
                call + 1,
                b,
                &est,
                problem.policy.as_ref(),
                theta,
                &pi,
                &r,
                0.0,
            )
            .0,
        );
        sx.push(
            &sample::kernel_gradient_estimate(
                &mut sampler,
                11,
                call + 2,
                b,
                &est,
                problem.kernel.as_ref(),
                xi,
                &r,
                0.0,
                shape.n_actions,
            )
            .0,
        );
    }
    let (zl, zt, zx) = (sl.worst_z(&e.occupancy), st.worst_z(&gt), sx.worst_z(&gx));
    assert!(
        zl < 4.0,
        "{tag}: occupancy estimate off by {zl:.2} standard errors"
    );
    assert!(
        zt < 4.0,
        "{tag}: policy gradient estimate off by {zt:.2} standard errors"
    );
    assert!(
        zx < 4.0,
        "{tag}: kernel gradient estimate off by {zx:.2} standard errors"
    );
}

/// An interior point away from the preset's start: a perturbed, projected policy.
fn interior_theta(p: &PaperAppendixA) -> Vec<f64> {
    let mut theta = p.theta0.clone();
    for (i, t) in theta.iter_mut().enumerate() {
        *t += 0.05 * ((i * 7 % 11) as f64 / 11.0 - 0.5);
    }
    p.problem.policy.project(&mut theta);
    theta
}

#[test]
fn preset_estimators_are_unbiased() {
    let p = PaperAppendixA::new();
    let theta = interior_theta(&p);
    for mode in [HorizonMode::Truncated, HorizonMode::Random] {
        check(
            &p.problem,
            &theta,
            &p.xi0,
            mode,
            &format!("direct/direct {mode:?}"),
        );
    }
}

#[test]
fn softmax_estimators_are_unbiased() {
    let p = PaperAppendixA::new();
    let shape = p.problem.shape();
    let soft: Arc<dyn PolicyParameterization> = Arc::new(Softmax::new(shape, 10.0));
    let problem = Problem::new(
        &p.mdp,
        p.problem.utility.clone(),
        soft,
        p.problem.kernel.clone(),
        EvalSettings::default(),
    );
    let theta: Vec<f64> = (0..shape.len())
        .map(|i| ((i * 13 % 7) as f64 - 3.0) * 0.3)
        .collect();
    for mode in [HorizonMode::Truncated, HorizonMode::Random] {
        check(
            &problem,
            &theta,
            &p.xi0,
            mode,
            &format!("softmax/direct {mode:?}"),
        );
    }
}

/// Four states, two actions, rows of two or three next states with their own costs; a
/// utility of state entropy plus a linear cost on those transitions. Returns the problem, θ
/// and ξ.
fn transition_cost_problem() -> (Problem, Vec<f64>, Vec<f64>) {
    let mut b = MdpBuilder::new(4, 2, Sense::Cost);
    for s in 0..4 {
        for a in 0..2 {
            let k = 2 + (s + a) % 2;
            for j in 0..k {
                let t = (s + a + 2 * j) % 4;
                b.add_transition_with_cost(s, a, t, 1.0 / k as f64, (j as f64) - 0.3 * a as f64);
            }
        }
    }
    let mdp = b.gamma(0.8).build().unwrap();
    let tc = mdp.transition_cost().unwrap().clone();
    let shape = rrl::utility::Shape::new(4, 2);
    let utility: Arc<dyn Utility> = Arc::new(
        Sum::new(vec![
            (0.5, Box::new(StateEntropy) as Box<dyn Utility>),
            (
                1.0,
                Box::new(OnTransitions::new(Box::new(Linear::new(vec![0.1; 8])), tc)),
            ),
        ])
        .unwrap(),
    );
    let problem = Problem::new(
        &mdp,
        utility,
        Arc::new(Direct::new(shape, 0.0)),
        Arc::new(DirectKernel::new(mdp.kernel().pattern().clone())),
        EvalSettings::default(),
    );
    let theta = vec![0.3, 0.7, 0.6, 0.4, 0.5, 0.5, 0.2, 0.8];
    let xi = mdp.kernel().values().to_vec();
    (problem, theta, xi)
}

#[test]
fn transition_cost_estimators_are_unbiased() {
    let (problem, theta, xi) = transition_cost_problem();
    for mode in [HorizonMode::Truncated, HorizonMode::Random] {
        check(
            &problem,
            &theta,
            &xi,
            mode,
            &format!("transition costs {mode:?}"),
        );
    }
}

/// `x` less its mean on every row `ptr[r]..ptr[r + 1]`: the part tangent to the simplices
/// (what Algorithm 1's projected steps use).
fn tangent(x: &[f64], ptr: &[usize]) -> Vec<f64> {
    let mut out = x.to_vec();
    for r in 0..ptr.len() - 1 {
        let row = &mut out[ptr[r]..ptr[r + 1]];
        let mean = row.iter().sum::<f64>() / row.len() as f64;
        row.iter_mut().for_each(|v| *v -= mean);
    }
    out
}

/// Policy (rows of A actions) and kernel (pattern rows) tangent parts.
fn rows_of(problem: &Problem) -> (Vec<usize>, Vec<usize>) {
    let shape = problem.shape();
    let policy_rows = (0..=shape.n_states).map(|s| s * shape.n_actions).collect();
    (policy_rows, problem.kernel.pattern().row_ptr().to_vec())
}

/// Estimates of the θ and ξ gradients from `reps` batches of `b` at (θ, ξ), with the exact
/// pseudo-cost and `baseline`, projected on the tangent spaces.
#[allow(clippy::type_complexity)]
fn tangent_estimates(
    problem: &Problem,
    theta: &[f64],
    xi: &[f64],
    mode: HorizonMode,
    b: Batch,
    reps: usize,
    baseline: Option<f64>,
) -> (Vec<Vec<f64>>, Vec<Vec<f64>>, Vec<f64>, Vec<f64>) {
    let shape = problem.shape();
    let (ws, gt, gx) = exact_gradients(problem, theta, xi);
    let e = ws.evaluator.last().clone();
    let pi = problem.policy_of(theta);
    let kernel = problem.kernel.kernel(xi);
    let mut sampler = Sampler::new(kernel.pattern(), kernel.values(), &pi, &problem.initial);
    let r = e.pseudo_cost.clone();
    let est = EstimatorSettings {
        gamma: problem.gamma,
        horizon_mode: mode,
        scale: 1.0,
        floor: 0.0,
    };
    // The baseline from the exact occupancy (the estimator's λ̂ stands in for it).
    let bl = baseline.unwrap_or_else(|| sample::scalar_baseline(&e.occupancy, &r));
    let (pr, kr) = rows_of(problem);
    let (mut th, mut xs) = (Vec::new(), Vec::new());
    for rep in 0..reps {
        let call = 2 * rep as u64;
        let t = sample::policy_gradient_estimate(
            &mut sampler,
            5,
            call,
            b,
            &est,
            problem.policy.as_ref(),
            theta,
            &pi,
            &r,
            bl,
        )
        .0;
        let x = sample::kernel_gradient_estimate(
            &mut sampler,
            5,
            call + 1,
            b,
            &est,
            problem.kernel.as_ref(),
            xi,
            &r,
            bl,
            shape.n_actions,
        )
        .0;
        th.push(tangent(&t, &pr));
        xs.push(tangent(&x, &kr));
    }
    (th, xs, tangent(&gt, &pr), tangent(&gx, &kr))
}

/// The `baseline` estimators are unbiased for the tangent gradients (SPEC §6): within 4
/// standard errors of the exact ones, in both horizon modes.
#[test]
fn baseline_estimators_are_unbiased_on_the_tangent_space() {
    let p = PaperAppendixA::new();
    let theta = interior_theta(&p);
    let b = Batch {
        trajectories: 64,
        horizon: 400,
    };
    for mode in [HorizonMode::Truncated, HorizonMode::Random] {
        let (th, xs, gt, gx) = tangent_estimates(&p.problem, &theta, &p.xi0, mode, b, 300, None);
        let (mut st, mut sx) = (Stats::new(gt.len()), Stats::new(gx.len()));
        th.iter().for_each(|t| st.push(t));
        xs.iter().for_each(|x| sx.push(x));
        let (zt, zx) = (st.worst_z(&gt), sx.worst_z(&gx));
        assert!(
            zt < 4.0,
            "{mode:?}: policy tangent off by {zt:.2} standard errors"
        );
        assert!(
            zx < 4.0,
            "{mode:?}: kernel tangent off by {zx:.2} standard errors"
        );
    }
}

/// At the preset's start with the paper's batch (m = 10, H = 100) the baseline cuts the
/// kernel gradient's variance (tangent part, summed over entries) at least 100-fold.
#[test]
fn baseline_cuts_the_kernel_gradient_variance() {
    let p = PaperAppendixA::new();
    let b = Batch {
        trajectories: 10,
        horizon: 100,
    };
    let total_variance = |xs: &[Vec<f64>]| -> f64 {
        let n = xs.len() as f64;
        (0..xs[0].len())
            .map(|k| {
                let mean = xs.iter().map(|x| x[k]).sum::<f64>() / n;
                xs.iter().map(|x| (x[k] - mean).powi(2)).sum::<f64>() / (n - 1.0)
            })
            .sum()
    };
    let run = |baseline| {
        tangent_estimates(
            &p.problem,
            &p.theta0,
            &p.xi0,
            HorizonMode::Truncated,
            b,
            200,
            baseline,
        )
        .1
    };
    let plain = total_variance(&run(Some(0.0)));
    let with = total_variance(&run(None));
    assert!(
        plain >= 100.0 * with,
        "variance {plain:.3e} without, {with:.3e} with the baseline: only {:.0}x",
        plain / with
    );
}

/// `model-based` estimates at (θ, ξ) from `reps` calls, each with an occupancy batch and a
/// gradient batch of `b` (SPEC §6), tangent parts, beside the exact tangent gradients.
#[allow(clippy::type_complexity)]
fn model_based_estimates(
    problem: &Problem,
    theta: &[f64],
    xi: &[f64],
    mode: HorizonMode,
    b: Batch,
    reps: usize,
    jackknife: bool,
) -> (Vec<Vec<f64>>, Vec<Vec<f64>>, Vec<f64>, Vec<f64>) {
    let (mut ws, gt, gx) = exact_gradients(problem, theta, xi);
    let pi = problem.policy_of(theta);
    let kernel = problem.kernel.kernel(xi);
    let mut sampler = Sampler::new(kernel.pattern(), kernel.values(), &pi, &problem.initial);
    let est = EstimatorSettings {
        gamma: problem.gamma,
        horizon_mode: mode,
        scale: problem.settings.occupancy.scale(problem.gamma),
        floor: 0.0,
    };
    let (pr, kr) = rows_of(problem);
    let mut plug = sample::ModelBased::default();
    let (mut th, mut xs) = (Vec::new(), Vec::new());
    for rep in 0..reps {
        let call = 2 * rep as u64;
        let (c1, n1) = sample::transition_counts(&mut sampler, 9, call, b, &est);
        let (c2, n2) = sample::transition_counts(&mut sampler, 9, call + 1, b, &est);
        assert_eq!((c1.total(), c2.total()), (n1, n2), "every step is counted");
        let (t, x) = plug
            .estimate(problem, &mut ws, theta, xi, &c1, &c2, jackknife, 0.0)
            .unwrap();
        th.push(tangent(&t, &pr));
        xs.push(tangent(&x, &kr));
    }
    (th, xs, tangent(&gt, &pr), tangent(&gx, &kr))
}

fn distance(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).powi(2))
        .sum::<f64>()
        .sqrt()
}

fn norm(a: &[f64]) -> f64 {
    a.iter().map(|x| x * x).sum::<f64>().sqrt()
}

/// Root-mean-square relative error of the (θ, ξ) tangent estimates against the exact ones.
fn rms_relative_error(th: &[Vec<f64>], xs: &[Vec<f64>], gt: &[f64], gx: &[f64]) -> f64 {
    let exact = norm(gt).hypot(norm(gx));
    let mse = th
        .iter()
        .zip(xs)
        .map(|(t, x)| distance(t, gt).powi(2) + distance(x, gx).powi(2))
        .sum::<f64>()
        / th.len() as f64;
    mse.sqrt() / exact
}

/// The `model-based` estimate is consistent: on the preset its relative error (tangent parts,
/// where the signal is 10⁻⁴ of the raw gradient's size) shrinks like `1/√m`: each tenfold
/// batch divides it by about √10 ≈ 3.2.
#[test]
fn model_based_converges_like_one_over_root_m() {
    let p = PaperAppendixA::new();
    let theta = interior_theta(&p);
    let errors: Vec<f64> = [100, 1000, 10000]
        .iter()
        .map(|&m| {
            let b = Batch {
                trajectories: m,
                horizon: 100,
            };
            let (th, xs, gt, gx) = model_based_estimates(
                &p.problem,
                &theta,
                &p.xi0,
                HorizonMode::Truncated,
                b,
                12,
                true,
            );
            rms_relative_error(&th, &xs, &gt, &gx)
        })
        .collect();
    eprintln!("relative errors at m = 100, 1000, 10000: {errors:?}");
    for w in errors.windows(2) {
        let ratio = w[0] / w[1];
        assert!(
            (2.0..5.0).contains(&ratio),
            "errors {errors:?}: a tenfold batch divided the error by {ratio:.2}, not about 3.2"
        );
    }
    assert!(errors[2] < 0.4, "errors {errors:?}");
}

/// Consistency beyond the preset, where the tangent signal is strong: costs on transitions
/// with a direct policy, and with a softmax policy, the normalized occupancy and the random
/// horizon: within a few percent of the exact tangent gradients at a large batch.
#[test]
fn model_based_is_consistent_for_other_problems() {
    let b = Batch {
        trajectories: 2000,
        horizon: 100,
    };
    let (problem, theta, xi) = transition_cost_problem();
    let (th, xs, gt, gx) =
        model_based_estimates(&problem, &theta, &xi, HorizonMode::Truncated, b, 4, true);
    let e = rms_relative_error(&th, &xs, &gt, &gx);
    eprintln!("direct: {e}");
    assert!(e < 0.05, "costs on transitions: error {e:.3}");

    let shape = problem.shape();
    let softmax = Problem {
        policy: Arc::new(Softmax::new(shape, 10.0)),
        settings: EvalSettings {
            occupancy: rrl::eval::OccupancyMode::Normalized,
            ..EvalSettings::default()
        },
        ..problem.clone()
    };
    let theta: Vec<f64> = (0..shape.len())
        .map(|i| ((i * 13 % 7) as f64 - 3.0) * 0.3)
        .collect();
    let (th, xs, gt, gx) =
        model_based_estimates(&softmax, &theta, &xi, HorizonMode::Random, b, 4, true);
    let e = rms_relative_error(&th, &xs, &gt, &gx);
    eprintln!("softmax: {e}");
    assert!(
        e < 0.05,
        "softmax, normalized, random horizon: error {e:.3}"
    );
}

/// The jackknife removes most of the plug-in's bias: at the preset's start with m = 10
/// trajectories per batch, the mean of many estimates (the same samples with and without)
/// is closer to the exact tangent gradient with it than without.
#[test]
fn jackknife_reduces_the_model_based_bias() {
    let p = PaperAppendixA::new();
    let problem = &p.problem;
    let (theta, xi) = (&p.theta0, &p.xi0);
    let b = Batch {
        trajectories: 10,
        horizon: 100,
    };
    let (np, nk) = (problem.policy.n_params(), problem.kernel.n_params());
    let (mut ws, gt, gx) = exact_gradients(problem, theta, xi);
    let (pr, kr) = rows_of(problem);
    let exact = [tangent(&gt, &pr), tangent(&gx, &kr)].concat();
    let pi = problem.policy_of(theta);
    let mut sampler = Sampler::new(problem.kernel.pattern(), xi, &pi, &problem.initial);
    let est = EstimatorSettings {
        gamma: problem.gamma,
        horizon_mode: HorizonMode::Truncated,
        scale: 1.0,
        floor: 0.0,
    };
    let mut plug = sample::ModelBased::default();
    let calls = 60_000;
    let (mut plain, mut jack) = (vec![0.0; exact.len()], vec![0.0; exact.len()]);
    let (mut t, mut x) = (vec![0.0; np], vec![0.0; nk]);
    let mut g = |c: &sample::TransitionCounts| -> Vec<f64> {
        plug.gradients(problem, &mut ws, theta, xi, c, 0.0, &mut t, &mut x)
            .unwrap();
        [tangent(&t, &pr), tangent(&x, &kr)].concat()
    };
    for call in 0..calls {
        let (c1, _) = sample::transition_counts(&mut sampler, 4, 2 * call, b, &est);
        let (c2, _) = sample::transition_counts(&mut sampler, 4, 2 * call + 1, b, &est);
        let (all, g1, g2) = (g(&c1.merged(&c2)), g(&c1), g(&c2));
        for k in 0..exact.len() {
            plain[k] += all[k] / calls as f64;
            jack[k] += (2.0 * all[k] - 0.5 * (g1[k] + g2[k])) / calls as f64;
        }
    }
    let bias = |m: &[f64]| distance(m, &exact) / norm(&exact);
    let (bp, bj) = (bias(&plain), bias(&jack));
    eprintln!("relative bias at m = 10: plain {bp:.4}, jackknife {bj:.4}");
    assert!(
        bj < 0.5 * bp,
        "relative bias {bp:.4} without the jackknife, {bj:.4} with it"
    );
}
