//! Running a loaded problem file: pick the algorithm by name, run it in the driver loop with
//! the caller's observers, and assemble a [`Solution`] (with the worst case of the returned
//! policy). Also the robust evaluation of a given policy.

use std::sync::Arc;

use super::algorithm1::{Algorithm1, Algorithm1Settings};
use super::algorithm2::{Algorithm2, Algorithm2Settings, DoubleLoop, DoubleLoopSettings};
use super::robust_dp::{DpSettings, RobustDp};
use super::{run, Limits, Observer, SolveError, Status};
use crate::eval::{Evaluator, Problem};
use crate::io::problem::LoadedProblem;
use crate::io::result::{rows, ResultKernel, Solution, SparseKernel};
use crate::kernel::DirectKernel;
use crate::model::{Kernel, Sense};
use crate::robust::{
    robust_evaluate, BellmanWorkspace, LinearEval, Nature, RobustEvalSettings, RobustMdp,
};
use crate::utility::Shape;

/// Algorithm names `solve` accepts.
pub const ALGORITHMS: [&str; 5] = [
    "ppi",
    "robust-vi",
    "robust-vi-gs",
    "robust-mpi",
    "algorithm1",
];

/// Why a problem could not be run.
#[derive(Debug, thiserror::Error)]
pub enum DispatchError {
    #[error(transparent)]
    Problem(#[from] crate::io::problem::ProblemError),
    #[error(transparent)]
    Solve(#[from] SolveError),
    #[error(transparent)]
    Eval(#[from] crate::eval::EvalError),
}

/// The default algorithm: exact robust DP for a linear utility, Algorithm 1 otherwise.
pub fn default_algorithm(lp: &LoadedProblem) -> &'static str {
    if lp.is_linear() {
        "ppi"
    } else {
        "algorithm1"
    }
}

fn settings_of<T: for<'de> serde::Deserialize<'de>>(
    lp: &LoadedProblem,
    algorithm: &str,
) -> Result<T, DispatchError> {
    toml::Value::Table(lp.solver.settings.clone())
        .try_into()
        .map_err(|e: toml::de::Error| {
            lp.error(
                "[solver]",
                format!("{} (settings of {algorithm})", e.message()),
            )
            .into()
        })
}

/// Whether the utility is a per-step cost (linear or entropy-regularized), whose objective
/// and values are reported in the model's sense.
fn per_step(lp: &LoadedProblem) -> bool {
    lp.is_linear() || lp.utility.name() == "entropy-regularized"
}

/// Reported objective: model sense for a per-step cost, `f` otherwise.
fn report(lp: &LoadedProblem, f: f64) -> (f64, &'static str) {
    if per_step(lp) && lp.mdp.sense() == Sense::Reward {
        (-f, "reward")
    } else {
        (f, "cost")
    }
}

/// The values a result reports for a policy under a kernel: robust values for a linear
/// utility (computed by the caller), `V^r` of the pseudo-cost for the entropy-regularized one
/// (its regularized cost-to-go), in the model's sense; none for other utilities.
fn regularized_values(
    lp: &LoadedProblem,
    kernel: &Kernel,
    pi: &[f64],
) -> Result<Option<Vec<f64>>, DispatchError> {
    if lp.utility.name() != "entropy-regularized" {
        return Ok(None);
    }
    let shape = Shape::new(lp.mdp.n_states(), lp.mdp.n_actions());
    let mut ev = Evaluator::new(shape, lp.eval.clone());
    let e = ev.evaluate(
        lp.mdp.gamma(),
        lp.mdp.initial(),
        kernel,
        pi,
        lp.utility.as_ref(),
    )?;
    Ok(Some(
        e.v.iter().map(|&x| lp.mdp.to_model_sense(x)).collect(),
    ))
}

/// What a general-utility solver adds to its message: why it failed, and how often it kept
/// its iterate inside the simplex.
fn notes(failure: &Option<String>, interior: usize) -> String {
    let mut out = String::new();
    if let Some(f) = failure {
        out.push_str(&format!(
            "; failed: {f} (the result is the last good iterate)"
        ));
    }
    if interior > 0 {
        out.push_str(&format!(
            "; {interior} steps shortened to stay where the utility is defined (strictly inside the simplex or the constraints)"
        ));
    }
    out
}

/// Runs `algorithm` (or the problem's, or the default) on a loaded problem. A reported
/// kernel outside the set makes the status `failed`.
pub fn solve(
    lp: &LoadedProblem,
    algorithm: Option<&str>,
    seed: Option<u64>,
    observers: &mut [&mut dyn Observer],
    limits: Limits,
) -> Result<Solution, DispatchError> {
    let limits = Limits {
        log_every: limits.log_every.or(lp.solver.log_every),
        ..limits
    };
    Ok(guard_kernel(
        lp,
        solve_unguarded(lp, algorithm, seed, observers, limits)?,
    ))
}

fn solve_unguarded(
    lp: &LoadedProblem,
    algorithm: Option<&str>,
    seed: Option<u64>,
    observers: &mut [&mut dyn Observer],
    limits: Limits,
) -> Result<Solution, DispatchError> {
    let name = algorithm
        .map(str::to_string)
        .or_else(|| lp.solver.algorithm.clone())
        .unwrap_or_else(|| default_algorithm(lp).to_string());
    let seed = seed.or(lp.solver.seed);
    let na = lp.mdp.n_actions();
    let dp_method = match name.as_str() {
        "ppi" => Some(super::DpMethod::PartialPolicyIteration),
        "robust-vi" => Some(super::DpMethod::ValueIteration),
        "robust-vi-gs" => Some(super::DpMethod::GaussSeidel),
        "robust-mpi" => Some(super::DpMethod::ModifiedPolicyIteration),
        _ => None,
    };
    if let Some(method) = dp_method {
        if !lp.is_linear() {
            return Err(lp
                .error(
                    "[solver] algorithm",
                    format!(
                        "{name} solves linear utilities only; [utility] kind is {:?} (use algorithm1)",
                        lp.utility_spec.kind
                    ),
                )
                .into());
        }
        let mut s: DpSettings = settings_of(lp, &name)?;
        s.method = method;
        let rm = linear_rmdp(lp, s.nature);
        let settings_json = serde_json::to_value(&s).expect("settings serialize");
        let mut r = run(RobustDp::new(rm, s.clone())?, observers, limits)?;
        // The solver's kernel buffer goes before the evaluation makes its own (the nominal
        // kernel shares the model's values).
        r.kernel = lp.set.nominal().clone();
        // The worst case of the returned policy, by robust policy evaluation.
        let (v, xi, _) = policy_worst_case(lp, s.nature, &r.policy, s.tolerance)?;
        let kernel = Kernel::new(lp.set.pattern().clone(), xi);
        let occ = occupancy(lp, &kernel, &r.policy)?;
        let rho = lp.mdp.initial();
        let worst: f64 = rho.iter().zip(&v).map(|(a, b)| a * b).sum();
        let (objective, sense) = report(lp, r.objective * lp.mdp.sense().sign());
        return Ok(Solution {
            status: r.status,
            message: r.message,
            command: "solve".into(),
            algorithm: name,
            objective,
            objective_sense: sense.into(),
            worst_case: report(lp, worst).0,
            lower_bound: None,
            gap: None,
            policy: rows(&r.policy, na),
            kernel: ResultKernel::sparse(&kernel),
            values: Some(v.iter().map(|&x| lp.mdp.to_model_sense(x)).collect()),
            occupancy: rows(&occ, na),
            iterations: r.iterations,
            samples: 0,
            seconds: r.seconds,
            seed,
            settings: serde_json::json!({ "problem": lp.spec, "solver": settings_json }),
            rrl_version: crate::VERSION.into(),
        });
    }
    match name.as_str() {
        "algorithm1" => {
            let mut s: Algorithm1Settings = settings_of(lp, &name)?;
            if let Some(seed) = seed {
                s.seed = seed;
            }
            let problem = Problem::new(
                &lp.mdp,
                lp.utility.clone(),
                lp.policy.clone(),
                Arc::new(DirectKernel::new(lp.set.pattern().clone())),
                lp.eval.clone(),
            );
            let (theta0, start_note) = match general_start(lp, &name)? {
                Ok(s) => s,
                Err(sol) => return Ok(*sol),
            };
            let xi0 = lp.set.nominal().values().to_vec();
            let settings_json = serde_json::to_value(&s).expect("settings serialize");
            let alg = Algorithm1::new(&problem, lp.set.as_ref(), s.clone(), theta0, xi0)?;
            let r = run(alg, observers, limits)?;
            let ev = robust_evaluate(
                &lp.mdp,
                lp.set.as_ref(),
                lp.utility.as_ref(),
                &r.policy,
                &RobustEvalSettings {
                    eval: lp.eval.clone(),
                    seed: s.seed,
                    ..RobustEvalSettings::default()
                },
            )?;
            let (objective, sense) = report(lp, r.objective);
            let values = if lp.is_linear() {
                let (v, _, _) = policy_worst_case(lp, Nature::Adversarial, &r.policy, 1e-9)?;
                Some(v.iter().map(|&x| lp.mdp.to_model_sense(x)).collect())
            } else {
                regularized_values(lp, &ev.kernel, &r.policy)?
            };
            let floor = if r.interior_steps > 0 {
                format!(" (floor {:e})", super::algorithm1::INTERIOR_FLOOR)
            } else {
                String::new()
            };
            Ok(Solution {
                status: r.status,
                message: format!(
                    "algorithm1 finished ({:?}): F = {:.6e} at the returned iterate, gradient mappings ‖G_θ‖ = {:.3e}, ‖G_ξ‖ = {:.3e}; worst case of the policy {:.6e}{}{floor}{}",
                    r.status, r.objective, r.grad_map_theta, r.grad_map_xi, ev.value,
                    notes(&r.failure, r.interior_steps),
                    start_note.map(|n| format!("; {n}")).unwrap_or_default()
                ),
                command: "solve".into(),
                algorithm: name,
                objective,
                objective_sense: sense.into(),
                worst_case: report(lp, ev.value).0,
                lower_bound: None,
                gap: None,
                policy: rows(&r.policy, na),
                kernel: ResultKernel::sparse(&ev.kernel),
                values,
                occupancy: rows(&ev.occupancy, na),
                iterations: s.k + s.k2,
                samples: r.samples,
                seconds: r.seconds,
                seed: Some(s.seed),
                settings: serde_json::json!({ "problem": lp.spec, "solver": settings_json }),
                rrl_version: crate::VERSION.into(),
            })
        }
        "algorithm2" | "double-loop" => {
            let (theta0, start_note) = match general_start(lp, &name)? {
                Ok(s) => s,
                Err(sol) => return Ok(*sol),
            };
            let (r, settings_json) = if name == "algorithm2" {
                let mut s: Algorithm2Settings = settings_of(lp, &name)?;
                s.evaluation.eval = lp.eval.clone();
                let json = serde_json::to_value(&s).expect("settings serialize");
                let alg =
                    Algorithm2::new(&lp.mdp, lp.set.as_ref(), &lp.utility, lp.policy.clone(), s)?
                        .with_start(theta0);
                (run(alg, observers, limits)?, json)
            } else {
                let mut s: DoubleLoopSettings = settings_of(lp, &name)?;
                s.evaluation.eval = lp.eval.clone();
                let json = serde_json::to_value(&s).expect("settings serialize");
                let alg =
                    DoubleLoop::new(&lp.mdp, lp.set.as_ref(), &lp.utility, lp.policy.clone(), s)?
                        .with_start(theta0);
                (run(alg, observers, limits)?, json)
            };
            let occ = occupancy(lp, &r.kernel, &r.policy)?;
            let (w, sense) = report(lp, r.worst_case);
            let values = if lp.is_linear() {
                let (v, _, _) = policy_worst_case(lp, Nature::Adversarial, &r.policy, 1e-9)?;
                Some(v.iter().map(|&x| lp.mdp.to_model_sense(x)).collect())
            } else {
                regularized_values(lp, &r.kernel, &r.policy)?
            };
            Ok(Solution {
                status: r.status,
                message: format!(
                    "{name} ended ({:?}) after {} iterations: worst case of the best policy {:.9e}, {} candidate kernels{}{}",
                    r.status,
                    r.iterations,
                    r.worst_case,
                    r.candidates.len(),
                    notes(&r.failure, r.interior_steps),
                    start_note.map(|n| format!("; {n}")).unwrap_or_default()
                ),
                command: "solve".into(),
                algorithm: name,
                objective: w,
                objective_sense: sense.into(),
                worst_case: w,
                lower_bound: None,
                gap: None,
                policy: rows(&r.policy, na),
                kernel: ResultKernel::sparse(&r.kernel),
                values,
                occupancy: rows(&occ, na),
                iterations: r.iterations,
                samples: 0,
                seconds: r.seconds,
                seed,
                settings: serde_json::json!({ "problem": lp.spec, "solver": settings_json }),
                rrl_version: crate::VERSION.into(),
            })
        }
        other => Err(lp
            .error(
                "[solver] algorithm",
                format!("{other:?} is not one of {}", ALGORITHMS.join(", ")),
            )
            .into()),
    }
}

/// The robust MDP of the linear utility's cost (which a problem file may set apart from the
/// model's own), with its costs on transitions; only for a linear utility.
fn linear_rmdp(lp: &LoadedProblem, nature: Nature) -> RobustMdp<'_> {
    let cost = lp.utility.linear_cost().expect("a linear utility").to_vec();
    let tc = lp.utility.transition_cost();
    RobustMdp::with_costs(&lp.mdp, lp.set.as_ref(), nature, cost, tc)
}

/// Robust values and nature's worst kernel for a fixed policy (linear utility), to the given
/// accuracy of the values.
fn policy_worst_case(
    lp: &LoadedProblem,
    nature: Nature,
    pi: &[f64],
    tolerance: f64,
) -> Result<(Vec<f64>, Vec<f64>, f64), DispatchError> {
    let rm = linear_rmdp(lp, nature);
    let g = lp.mdp.gamma();
    let residual = tolerance * (1.0 - g) / g.max(1e-300) * 1e-3;
    Ok(rm.policy_values(
        pi,
        residual,
        10_000,
        &mut BellmanWorkspace::default(),
        &mut LinearEval::new(lp.eval.linear.clone()),
    )?)
}

fn occupancy(lp: &LoadedProblem, kernel: &Kernel, pi: &[f64]) -> Result<Vec<f64>, DispatchError> {
    let shape = Shape::new(lp.mdp.n_states(), lp.mdp.n_actions());
    let mut ev = Evaluator::new(shape, lp.eval.clone());
    // The occupancy does not depend on the utility (which may be undefined at `pi`).
    Ok(ev.occupancy(lp.mdp.gamma(), lp.mdp.initial(), kernel, pi)?)
}

/// A start `θ` with a note on how it was found, or the solution to report when there is none.
type StartOrEnd = Result<(Vec<f64>, Option<String>), Box<Solution>>;

/// Where a general-utility solver starts: `[policy] start` or the uniform policy, moved to a
/// strictly feasible one for a log barrier (SPEC §4). `Err` carries the solution to report
/// when there is none (status `infeasible` or `failed`).
fn general_start(lp: &LoadedProblem, name: &str) -> Result<StartOrEnd, DispatchError> {
    let uniform = lp.policy.uniform();
    let start_pi = match &lp.start {
        Some(pi) => pi.clone(),
        None => lp.policy.policy_of_theta(&uniform),
    };
    let theta_of = |pi: &[f64]| lp.policy.theta_of(pi).expect("checked when loaded");
    let given = |note: Option<String>| match &lp.start {
        Some(pi) => Ok(Ok((theta_of(pi), note))),
        None => Ok(Ok((uniform.clone(), note))),
    };
    match super::feasible::barrier_start(
        &lp.mdp,
        lp.set.as_ref(),
        lp.utility.as_ref(),
        &lp.eval,
        &start_pi,
    )? {
        super::feasible::Start::AsGiven => given(None),
        super::feasible::Start::Found { policy, note } => {
            let theta = lp.policy.theta_of(&policy);
            match theta {
                Some(t) => Ok(Ok((t, Some(note)))),
                None => given(Some(format!(
                    "{note}, but the {} parameterization cannot start there",
                    lp.policy.name()
                ))),
            }
        }
        super::feasible::Start::Infeasible {
            index,
            value,
            threshold,
            policy,
        } => {
            let sign = lp.mdp.sense().sign();
            let message = format!(
                "infeasible: no policy keeps constraint {index} strictly below its threshold under every kernel of the set; its smallest robust value is {:.9e} (threshold {:.9e}), attained by the reported policy (robust DP on the constraint cost)",
                sign * value,
                sign * threshold
            );
            Ok(Err(Box::new(early_solution(
                lp,
                name,
                Status::Infeasible,
                message,
                &policy,
                sign * value,
            )?)))
        }
        super::feasible::Start::NotFound { note } => Ok(Err(Box::new(early_solution(
            lp,
            name,
            Status::Failed,
            note,
            &start_pi,
            f64::NAN,
        )?))),
    }
}

/// A solution that ends before any solver runs (no feasible start).
fn early_solution(
    lp: &LoadedProblem,
    name: &str,
    status: Status,
    message: String,
    pi: &[f64],
    objective: f64,
) -> Result<Solution, DispatchError> {
    let kernel = lp.set.nominal().clone();
    Ok(Solution {
        status,
        message,
        command: "solve".into(),
        algorithm: name.into(),
        objective,
        objective_sense: "constraint".into(),
        worst_case: objective,
        lower_bound: None,
        gap: None,
        policy: rows(pi, lp.mdp.n_actions()),
        occupancy: rows(&occupancy(lp, &kernel, pi)?, lp.mdp.n_actions()),
        kernel: ResultKernel::sparse(&kernel),
        values: None,
        iterations: 0,
        samples: 0,
        seconds: 0.0,
        seed: None,
        settings: serde_json::json!({ "problem": lp.spec }),
        rrl_version: crate::VERSION.into(),
    })
}

/// Robust evaluation of a given policy: exact for a linear utility, successive linearization
/// otherwise (SPEC §9). A worst kernel outside the set makes the status `failed`.
pub fn evaluate(lp: &LoadedProblem, pi: &[f64]) -> Result<Solution, DispatchError> {
    Ok(guard_kernel(lp, evaluate_unguarded(lp, pi)?))
}

fn evaluate_unguarded(lp: &LoadedProblem, pi: &[f64]) -> Result<Solution, DispatchError> {
    let clock = std::time::Instant::now();
    let na = lp.mdp.n_actions();
    if lp.is_linear() {
        let (v, xi, residual) = policy_worst_case(lp, Nature::Adversarial, pi, 1e-9)?;
        let kernel = Kernel::new(lp.set.pattern().clone(), xi);
        let occ = occupancy(lp, &kernel, pi)?;
        let worst: f64 = lp.mdp.initial().iter().zip(&v).map(|(a, b)| a * b).sum();
        let (w, sense) = report(lp, worst);
        return Ok(Solution {
            status: Status::Converged,
            message: format!(
                "robust policy evaluation: worst case {w:.9} (Bellman residual {residual:.2e})"
            ),
            command: "evaluate".into(),
            algorithm: "robust-policy-evaluation".into(),
            objective: w,
            objective_sense: sense.into(),
            worst_case: w,
            lower_bound: None,
            gap: None,
            policy: rows(pi, na),
            kernel: ResultKernel::sparse(&kernel),
            values: Some(v.iter().map(|&x| lp.mdp.to_model_sense(x)).collect()),
            occupancy: rows(&occ, na),
            iterations: 1,
            samples: 0,
            seconds: clock.elapsed().as_secs_f64(),
            seed: None,
            settings: serde_json::json!({ "problem": lp.spec }),
            rrl_version: crate::VERSION.into(),
        });
    }
    let s = RobustEvalSettings {
        eval: lp.eval.clone(),
        ..RobustEvalSettings::default()
    };
    let ev = robust_evaluate(&lp.mdp, lp.set.as_ref(), lp.utility.as_ref(), pi, &s)?;
    let status = if ev.converged {
        Status::Converged
    } else {
        Status::MaxIterations
    };
    Ok(Solution {
        status,
        message: format!(
            "successive linearization from {} starts: worst case f = {:.9e} after {} steps{}",
            1 + s.extra_starts,
            ev.value,
            ev.iterations,
            if ev.converged {
                ""
            } else {
                " (some start hit the step limit)"
            }
        ),
        command: "evaluate".into(),
        algorithm: "successive-linearization".into(),
        objective: report(lp, ev.value).0,
        objective_sense: report(lp, ev.value).1.into(),
        worst_case: report(lp, ev.value).0,
        lower_bound: None,
        gap: None,
        policy: rows(pi, na),
        kernel: ResultKernel::sparse(&ev.kernel),
        values: regularized_values(lp, &ev.kernel, pi)?,
        occupancy: rows(&ev.occupancy, na),
        iterations: ev.iterations,
        samples: 0,
        seconds: clock.elapsed().as_secs_f64(),
        seed: None,
        settings: serde_json::json!({ "problem": lp.spec, "evaluation": s }),
        rrl_version: crate::VERSION.into(),
    })
}

/// Adds a certificate (lower bound and gap, SPEC §9) to a solution of `lp`, using the
/// solution's policy and kernel; bounds are reported in the solution's sense.
pub fn add_certificate(lp: &LoadedProblem, sol: &mut Solution) -> Result<(), DispatchError> {
    let pi: Vec<f64> = sol.policy.iter().flatten().copied().collect();
    let on_pattern = kernel_on_set(lp, sol);
    let c = crate::certify::certify(
        &lp.mdp,
        lp.set.as_ref(),
        lp.utility.as_ref(),
        &lp.eval,
        &pi,
        &[on_pattern.values()],
    )
    .map_err(|e| lp.error("(certificate)", e.to_string()))?;
    let (upper, _) = report(lp, c.upper);
    let (lower, _) = report(lp, c.lower);
    sol.worst_case = upper;
    sol.lower_bound = Some(lower);
    sol.gap = Some(c.gap);
    sol.message = format!(
        "{}; certificate: worst case {upper:.9}, bound {lower:.9}, gap {:.3e}",
        sol.message, c.gap
    );
    if let Some(t) = c.trouble {
        sol.status = Status::Failed;
        sol.message = format!("{}; certificate failed: {t}", sol.message);
    }
    Ok(())
}

/// The solution's kernel on the set's pattern (shared, not copied, when it is already there).
fn kernel_on_set(lp: &LoadedProblem, sol: &Solution) -> Kernel {
    let pattern = lp.set.pattern();
    match &sol.kernel {
        ResultKernel::Computed(SparseKernel(k)) if Arc::ptr_eq(k.pattern(), pattern) => k.clone(),
        other => Kernel::new(pattern.clone(), other.on_pattern(pattern)),
    }
}

/// Marks a solution failed when its kernel is not a member of the set (SPEC §3: every set
/// stays exact; a defect is a failure, never an answer).
fn guard_kernel(lp: &LoadedProblem, mut sol: Solution) -> Solution {
    let xi = kernel_on_set(lp, &sol);
    if let Some(t) = crate::ambiguity::kernel_trouble(lp.set.as_ref(), xi.values(), 1e-9) {
        sol.status = Status::Failed;
        sol.message = format!(
            "{}; failed: the reported kernel is invalid: {t}",
            sol.message
        );
    }
    sol
}
