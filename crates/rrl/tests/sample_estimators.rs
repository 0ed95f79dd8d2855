//! The estimators of SPEC §6 are unbiased: the mean of many independent batches agrees with the
//! exact values of SPEC §5 within 4 standard errors.

use std::sync::Arc;

use rrl::eval::{EvalSettings, Problem};
use rrl::policy::{PolicyParameterization, Softmax};
use rrl::preset::PaperAppendixA;
use rrl::sample::{self, Batch, EstimatorSettings, HorizonMode, Sampler};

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

fn check(problem: &Problem, theta: &[f64], xi: &[f64], mode: HorizonMode, tag: &str) {
    let shape = problem.shape();
    let mut ws = problem.workspace();
    let mut gt = vec![0.0; problem.policy.n_params()];
    let mut gx = vec![0.0; problem.kernel.n_params()];
    problem
        .gradients_into(&mut ws, theta, xi, &mut gt, &mut gx)
        .unwrap();
    let e = ws.evaluator.last().clone();
    let pi = problem.policy_of(theta);
    let kernel = problem.kernel.kernel(xi);
    let sampler = Sampler::new(kernel.pattern(), kernel.values(), &pi, &problem.initial);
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
        sl.push(&sample::occupancy_estimate(&sampler, 11, call, b, &est, shape).0);
        // The gradient estimators are checked with the exact pseudo-cost r = ∇f(λ).
        st.push(
            &sample::policy_gradient_estimate(
                &sampler,
                11,
                call + 1,
                b,
                &est,
                problem.policy.as_ref(),
                theta,
                &pi,
                &e.pseudo_cost,
            )
            .0,
        );
        sx.push(
            &sample::kernel_gradient_estimate(
                &sampler,
                11,
                call + 2,
                b,
                &est,
                problem.kernel.as_ref(),
                xi,
                &e.pseudo_cost,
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

#[test]
fn preset_estimators_are_unbiased() {
    let p = PaperAppendixA::new();
    // An interior point away from the start: a random policy and a perturbed kernel.
    let mut theta = p.theta0.clone();
    for (i, t) in theta.iter_mut().enumerate() {
        *t += 0.05 * ((i * 7 % 11) as f64 / 11.0 - 0.5);
    }
    p.problem.policy.project(&mut theta);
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
