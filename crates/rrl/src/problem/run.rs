//! Running a built problem: the algorithm its specification names runs in the driver loop
//! with the caller's observers, and the outcome becomes a [`Report`] (with the worst case of
//! the returned policy). Also the robust evaluation and the certificate of a given policy.

use std::sync::Arc;

use super::report::{
    fingerprint, Certificate, Command, KernelResponse, ObjectiveSense, Report, Settings,
};
use super::spec::Algorithm;
use super::Built;
use crate::eval::{Evaluator, Problem};
use crate::kernel::DirectKernel;
use crate::model::{Kernel, Sense};
use crate::robust::{
    robust_evaluate, BellmanWorkspace, LinearEval, Nature, RobustEvalSettings, RobustMdp,
};
use crate::solve::algorithm1::Algorithm1;
use crate::solve::algorithm2::{Algorithm2, DoubleLoop};
use crate::solve::robust_dp::{DpMethod, RobustDp};
use crate::solve::{run, Limits, Observer, SolveError, Status};
use crate::utility::Shape;

/// Why a problem could not be run.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// Bad input: the problem (or a policy given for it) cannot be used.
    #[error(transparent)]
    Problem(#[from] super::ProblemError),
    /// A solver refused its settings or failed outside its iterations.
    #[error(transparent)]
    Solve(#[from] SolveError),
    /// An exact evaluation failed.
    #[error(transparent)]
    Eval(#[from] crate::eval::EvalError),
}

/// Whether the utility is a per-step cost (linear or entropy-regularized), whose objective
/// and values are reported in the model's sense.
fn per_step(b: &Built) -> bool {
    b.is_linear() || b.utility.name() == "entropy-regularized"
}

/// Reported objective: model sense for a per-step cost, `f` otherwise.
fn report(b: &Built, f: f64) -> (f64, ObjectiveSense) {
    if per_step(b) && b.mdp.sense() == Sense::Reward {
        (-f, ObjectiveSense::Reward)
    } else {
        (f, ObjectiveSense::Cost)
    }
}

/// The values a result reports for a policy under a kernel: robust values for a linear
/// utility (computed by the caller), `V^r` of the pseudo-cost for the entropy-regularized one
/// (its regularized cost-to-go), in the model's sense; none for other utilities.
fn regularized_values(
    b: &Built,
    kernel: &Kernel,
    pi: &[f64],
) -> Result<Option<Vec<f64>>, RunError> {
    if b.utility.name() != "entropy-regularized" {
        return Ok(None);
    }
    let shape = Shape::new(b.mdp.n_states(), b.mdp.n_actions());
    let mut ev = Evaluator::new(shape, b.eval.clone());
    let e = ev.evaluate(
        b.mdp.gamma(),
        b.mdp.initial(),
        kernel,
        pi,
        b.utility.as_ref(),
    )?;
    Ok(Some(e.v.iter().map(|&x| b.mdp.to_model_sense(x)).collect()))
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

/// A report's fields that every solver fills the same way.
struct Common {
    algorithm: Algorithm,
    seed: Option<u64>,
}

impl Common {
    #[allow(clippy::too_many_arguments)]
    fn report(
        self,
        status: Status,
        message: String,
        (objective, sense): (f64, ObjectiveSense),
        worst_case: f64,
        policy: Vec<f64>,
        kernel: Kernel,
        values: Option<Vec<f64>>,
        occupancy: Vec<f64>,
        (iterations, samples, seconds): (usize, u64, f64),
    ) -> Report {
        Report {
            command: Command::Solve,
            status,
            message,
            algorithm: self.algorithm.name().to_string(),
            objective,
            objective_sense: sense,
            worst_case,
            certificate: None,
            policy,
            kernel,
            values,
            occupancy,
            iterations,
            samples,
            seconds,
            seed: self.seed,
            settings: Settings::Solver(self.algorithm),
            kernel_response: None,
        }
    }
}

/// Runs the problem's algorithm (see [`super::ProblemSpec::algorithm`]) with its settings
/// and seed in the driver loop, and reports the returned policy with its worst case. A
/// reported kernel outside the set makes the status `failed`.
pub fn solve(
    b: &Built,
    observers: &mut [&mut dyn Observer],
    limits: Limits,
) -> Result<Report, RunError> {
    let limits = Limits {
        log_every: limits.log_every.or(b.spec.solver.log_every),
        ..limits
    };
    let report = solve_unguarded(b, observers, limits).map_err(|e| located(b, e))?;
    Ok(guard_kernel(b, report))
}

/// A solver's refusal of one of its settings as bad input at that key of the problem (with
/// the file, and the line where the problem came from a file).
fn located(b: &Built, e: RunError) -> RunError {
    match e {
        RunError::Solve(SolveError::Setting {
            field,
            value,
            reason,
        }) => {
            let key = match field {
                "policy" => "[policy] parameterization".to_string(),
                "start" => "[policy] start".to_string(),
                f => format!("[solver] {f}"),
            };
            b.error(&key, format!("{value}: {reason}")).into()
        }
        e => e,
    }
}

fn solve_unguarded(
    b: &Built,
    observers: &mut [&mut dyn Observer],
    limits: Limits,
) -> Result<Report, RunError> {
    let algorithm = b.spec.algorithm();
    let name = algorithm.name();
    let seed = b.spec.solver.seed;
    let dp = match &algorithm {
        Algorithm::Ppi(s) => Some((s, DpMethod::PartialPolicyIteration)),
        Algorithm::RobustVi(s) => Some((s, DpMethod::ValueIteration)),
        Algorithm::RobustViGs(s) => Some((s, DpMethod::GaussSeidel)),
        Algorithm::RobustMpi(s) => Some((s, DpMethod::ModifiedPolicyIteration)),
        _ => None,
    };
    if let Some((s, method)) = dp {
        if !b.is_linear() {
            return Err(b
                .error(
                    "[solver] algorithm",
                    format!(
                        "{name} solves linear utilities only; [utility] kind is {:?} (use algorithm1)",
                        b.spec.utility.kind.name()
                    ),
                )
                .into());
        }
        let mut s = s.clone();
        s.method = method;
        let rm = linear_rmdp(b, s.nature);
        let mut r = run(RobustDp::new(rm, s.clone())?, observers, limits)?;
        // The solver's kernel buffer goes before the evaluation makes its own (the nominal
        // kernel shares the model's values).
        r.kernel = b.set.nominal().clone();
        // The worst case of the returned policy, by robust policy evaluation.
        let pv = policy_worst_case(b, s.nature, &r.policy, s.tolerance)?;
        let (v, kernel) = (pv.values, pv.kernel);
        let occ = occupancy(b, &kernel, &r.policy)?;
        let rho = b.mdp.initial();
        let worst: f64 = rho.iter().zip(&v).map(|(a, b)| a * b).sum();
        let response = KernelResponse {
            nature: s.nature,
            values: pv.responds_to,
            fingerprint: fingerprint(&kernel, &r.policy),
        };
        let common = Common {
            algorithm: Algorithm::from_dp(name, s),
            seed,
        };
        let mut report = common.report(
            r.status,
            r.message,
            report(b, r.objective * b.mdp.sense().sign()),
            report(b, worst).0,
            r.policy,
            kernel,
            Some(v.iter().map(|&x| b.mdp.to_model_sense(x)).collect()),
            occ,
            (r.iterations, 0, r.seconds),
        );
        report.kernel_response = Some(response);
        return Ok(report);
    }
    match algorithm {
        Algorithm::Algorithm1(mut s) => {
            if let Some(seed) = seed {
                s.seed = seed;
            }
            let problem = Problem::new(
                &b.mdp,
                b.utility.clone(),
                b.policy.clone(),
                Arc::new(DirectKernel::new(b.set.pattern().clone())),
                b.eval.clone(),
            );
            let (theta0, start_note) = match general_start(b, &Algorithm::Algorithm1(s.clone()))? {
                Ok(s) => s,
                Err(sol) => return Ok(*sol),
            };
            let xi0 = b.set.nominal().values().to_vec();
            let alg = Algorithm1::new(&problem, b.set.as_ref(), s.clone(), theta0, xi0)?;
            let r = run(alg, observers, limits)?;
            let ev = robust_evaluate(
                &b.mdp,
                b.set.as_ref(),
                b.utility.as_ref(),
                &r.policy,
                &RobustEvalSettings {
                    eval: b.eval.clone(),
                    seed: s.seed,
                    ..RobustEvalSettings::default()
                },
            )?;
            let values = if b.is_linear() {
                let v = policy_worst_case(b, Nature::Adversarial, &r.policy, 1e-9)?.values;
                Some(v.iter().map(|&x| b.mdp.to_model_sense(x)).collect())
            } else {
                regularized_values(b, &ev.kernel, &r.policy)?
            };
            let floor = if r.interior_steps > 0 {
                format!(" (floor {:e})", crate::solve::algorithm1::INTERIOR_FLOOR)
            } else {
                String::new()
            };
            let message = format!(
                "algorithm1 finished ({:?}): F = {:.6e} at the returned iterate, gradient mappings ‖G_θ‖ = {:.3e}, ‖G_ξ‖ = {:.3e}; worst case of the policy {:.6e}{}{floor}{}",
                r.status, r.objective, r.grad_map_theta, r.grad_map_xi, ev.value,
                notes(&r.failure, r.interior_steps),
                start_note.map(|n| format!("; {n}")).unwrap_or_default()
            );
            let iterations = s.k + s.k2;
            let common = Common {
                seed: Some(s.seed),
                algorithm: Algorithm::Algorithm1(s),
            };
            Ok(common.report(
                r.status,
                message,
                report(b, r.objective),
                report(b, ev.value).0,
                r.policy,
                ev.kernel,
                values,
                ev.occupancy,
                (iterations, r.samples, r.seconds),
            ))
        }
        algorithm @ (Algorithm::Algorithm2(_) | Algorithm::DoubleLoop(_)) => {
            let (theta0, start_note) = match general_start(b, &algorithm)? {
                Ok(s) => s,
                Err(sol) => return Ok(*sol),
            };
            let (r, algorithm) = match algorithm {
                Algorithm::Algorithm2(mut s) => {
                    s.evaluation.eval = b.eval.clone();
                    let alg = Algorithm2::new(
                        &b.mdp,
                        b.set.as_ref(),
                        &b.utility,
                        b.policy.clone(),
                        s.clone(),
                    )?
                    .with_start(theta0);
                    (run(alg, observers, limits)?, Algorithm::Algorithm2(s))
                }
                Algorithm::DoubleLoop(mut s) => {
                    s.evaluation.eval = b.eval.clone();
                    let alg = DoubleLoop::new(
                        &b.mdp,
                        b.set.as_ref(),
                        &b.utility,
                        b.policy.clone(),
                        s.clone(),
                    )?
                    .with_start(theta0);
                    (run(alg, observers, limits)?, Algorithm::DoubleLoop(s))
                }
                _ => unreachable!("matched above"),
            };
            let occ = occupancy(b, &r.kernel, &r.policy)?;
            let (w, sense) = report(b, r.worst_case);
            let values = if b.is_linear() {
                let v = policy_worst_case(b, Nature::Adversarial, &r.policy, 1e-9)?.values;
                Some(v.iter().map(|&x| b.mdp.to_model_sense(x)).collect())
            } else {
                regularized_values(b, &r.kernel, &r.policy)?
            };
            let message = format!(
                "{name} ended ({:?}) after {} iterations: worst case of the best policy {:.9e}, {} candidate kernels{}{}{}",
                r.status,
                r.iterations,
                r.worst_case,
                r.candidates.len(),
                r.gap
                    .map(|g| format!(", certified gap {g:.3e}"))
                    .unwrap_or_default(),
                notes(&r.failure, r.interior_steps),
                start_note.map(|n| format!("; {n}")).unwrap_or_default()
            );
            let common = Common { algorithm, seed };
            Ok(common.report(
                r.status,
                message,
                (w, sense),
                w,
                r.policy,
                r.kernel,
                values,
                occ,
                (r.iterations, 0, r.seconds),
            ))
        }
        _ => unreachable!("robust DP is handled above"),
    }
}

/// The robust MDP of the linear utility's cost (which a problem may set apart from the
/// model's own), with its costs on transitions; only for a linear utility.
fn linear_rmdp(b: &Built, nature: Nature) -> RobustMdp<'_> {
    let cost = b.utility.linear_cost().expect("a linear utility").to_vec();
    let tc = b.utility.transition_cost();
    RobustMdp::with_costs(&b.mdp, b.set.as_ref(), nature, cost, tc)
}

/// Robust values and nature's worst kernel for a fixed policy (linear utility), to the given
/// accuracy of the values.
fn policy_worst_case(
    b: &Built,
    nature: Nature,
    pi: &[f64],
    tolerance: f64,
) -> Result<crate::robust::PolicyValues, RunError> {
    let rm = linear_rmdp(b, nature);
    let g = b.mdp.gamma();
    let residual = tolerance * (1.0 - g) / g.max(1e-300) * 1e-3;
    Ok(rm.policy_values(
        pi,
        residual,
        10_000,
        &mut BellmanWorkspace::default(),
        &mut LinearEval::new(b.eval.linear.clone()),
    )?)
}

fn occupancy(b: &Built, kernel: &Kernel, pi: &[f64]) -> Result<Vec<f64>, RunError> {
    let shape = Shape::new(b.mdp.n_states(), b.mdp.n_actions());
    let mut ev = Evaluator::new(shape, b.eval.clone());
    // The occupancy does not depend on the utility (which may be undefined at `pi`).
    Ok(ev.occupancy(b.mdp.gamma(), b.mdp.initial(), kernel, pi)?)
}

/// A start `θ` with a note on how it was found, or the report to give when there is none.
type StartOrEnd = Result<(Vec<f64>, Option<String>), Box<Report>>;

/// Where a general-utility solver starts: `[policy] start` or the uniform policy, moved to a
/// strictly feasible one for a log barrier (SPEC §4). `Err` carries the report to give
/// when there is none (status `infeasible` or `failed`).
fn general_start(b: &Built, algorithm: &Algorithm) -> Result<StartOrEnd, RunError> {
    let uniform = b.policy.uniform();
    let start_pi = match &b.start {
        Some(pi) => pi.clone(),
        None => b.policy.policy_of_theta(&uniform),
    };
    let theta_of = |pi: &[f64]| b.policy.theta_of(pi).expect("checked when built");
    let given = |note: Option<String>| match &b.start {
        Some(pi) => Ok(Ok((theta_of(pi), note))),
        None => Ok(Ok((uniform.clone(), note))),
    };
    match crate::solve::feasible::barrier_start(
        &b.mdp,
        b.set.as_ref(),
        b.utility.as_ref(),
        &b.eval,
        &start_pi,
    )? {
        crate::solve::feasible::Start::AsGiven => given(None),
        crate::solve::feasible::Start::Found { policy, note } => {
            let theta = b.policy.theta_of(&policy);
            match theta {
                Some(t) => Ok(Ok((t, Some(note)))),
                None => given(Some(format!(
                    "{note}, but the {} parameterization cannot start there",
                    b.policy.name()
                ))),
            }
        }
        crate::solve::feasible::Start::Infeasible {
            index,
            value,
            threshold,
            policy,
        } => {
            let sign = b.mdp.sense().sign();
            // Named at the threshold's key, with the file and line where there is one.
            let at = b.error(&format!("[utility] constraints[{index}].threshold"), "");
            let message = format!(
                "infeasible: {}: no policy keeps constraint {index} strictly below its threshold under every kernel of the set; its smallest robust value is {:.9e} (threshold {:.9e}), attained by the reported policy (robust DP on the constraint cost)",
                at.to_string().trim_end_matches(": ").trim_end(),
                sign * value,
                sign * threshold
            );
            Ok(Err(Box::new(early_report(
                b,
                algorithm,
                Status::Infeasible,
                message,
                &policy,
                sign * value,
            )?)))
        }
        crate::solve::feasible::Start::NotFound { note } => Ok(Err(Box::new(early_report(
            b,
            algorithm,
            Status::Failed,
            note,
            &start_pi,
            f64::NAN,
        )?))),
    }
}

/// A report that ends before any solver runs (no feasible start).
fn early_report(
    b: &Built,
    algorithm: &Algorithm,
    status: Status,
    message: String,
    pi: &[f64],
    objective: f64,
) -> Result<Report, RunError> {
    let kernel = b.set.nominal().clone();
    let mut r = Common {
        algorithm: algorithm.clone(),
        seed: None,
    }
    .report(
        status,
        message,
        (objective, ObjectiveSense::Constraint),
        objective,
        pi.to_vec(),
        kernel.clone(),
        None,
        occupancy(b, &kernel, pi)?,
        (0, 0, 0.0),
    );
    r.settings = Settings::None;
    Ok(r)
}

/// Robust evaluation of a given policy `π[s·A + a]`: exact for a linear utility, successive
/// linearization otherwise (SPEC §9). A worst kernel outside the set makes the status
/// `failed`.
pub fn evaluate(b: &Built, pi: &[f64]) -> Result<Report, RunError> {
    Ok(guard_kernel(b, evaluate_unguarded(b, pi.to_vec())?))
}

/// [`evaluate`] without the kernel guard.
fn evaluate_unguarded(b: &Built, pi: Vec<f64>) -> Result<Report, RunError> {
    let clock = std::time::Instant::now();
    if b.is_linear() {
        let crate::robust::PolicyValues {
            values: v,
            kernel: worst,
            responds_to,
            residual,
            status: pv_status,
        } = policy_worst_case(b, Nature::Adversarial, &pi, 1e-9)?;
        // With the nominal kernel alone, the worst kernel is the nominal one, shared.
        let kernel = worst;
        // Stalled means the linear solver's accuracy was reached above the residual asked for
        // (the values are as exact as double precision allows): still a converged evaluation.
        let status = match pv_status {
            Status::MaxIterations => Status::MaxIterations,
            _ => Status::Converged,
        };
        let occ = occupancy(b, &kernel, &pi)?;
        let worst: f64 = b.mdp.initial().iter().zip(&v).map(|(a, b)| a * b).sum();
        let response = KernelResponse {
            nature: Nature::Adversarial,
            values: responds_to,
            fingerprint: fingerprint(&kernel, &pi),
        };
        let (w, sense) = report(b, worst);
        let report = Report {
            command: Command::Evaluate,
            status,
            message: format!(
                "robust policy evaluation: worst case {w:.9} (Bellman residual {residual:.2e})"
            ),
            algorithm: "robust-policy-evaluation".into(),
            objective: w,
            objective_sense: sense,
            worst_case: w,
            certificate: None,
            policy: pi,
            kernel,
            values: Some(v.iter().map(|&x| b.mdp.to_model_sense(x)).collect()),
            occupancy: occ,
            iterations: 1,
            samples: 0,
            seconds: clock.elapsed().as_secs_f64(),
            seed: None,
            settings: Settings::None,
            kernel_response: Some(response),
        };
        return Ok(report);
    }
    let s = RobustEvalSettings {
        eval: b.eval.clone(),
        ..RobustEvalSettings::default()
    };
    let ev = robust_evaluate(&b.mdp, b.set.as_ref(), b.utility.as_ref(), &pi, &s)?;
    let status = ev.status;
    let (w, sense) = report(b, ev.value);
    let values = regularized_values(b, &ev.kernel, &pi)?;
    let report = Report {
        command: Command::Evaluate,
        status,
        message: format!(
            "successive linearization from {} starts: worst case f = {:.9e} after {} steps{}",
            1 + s.extra_starts,
            ev.value,
            ev.iterations,
            if ev.status == Status::Converged {
                ""
            } else {
                " (some start hit the step limit)"
            }
        ),
        algorithm: "successive-linearization".into(),
        objective: w,
        objective_sense: sense,
        worst_case: w,
        certificate: None,
        policy: pi,
        values,
        kernel: ev.kernel,
        occupancy: ev.occupancy,
        iterations: ev.iterations,
        samples: 0,
        seconds: clock.elapsed().as_secs_f64(),
        seed: None,
        settings: Settings::Evaluation(s),
        kernel_response: None,
    };
    Ok(report)
}

/// Adds a certificate (lower bound and gap, SPEC §9) to a report on `b`, from the report's
/// policy and kernel; bounds are given in the report's sense. The policy's worst case is found
/// again by robust evaluation (a solver's kernel need not be its policy's worst); for a given
/// policy, [`certify_policy`] certifies the evaluation it makes. A kernel that robust policy
/// evaluation gave (a linear utility's) is let go while the others are bounded and built
/// again from the values it responds to (the same bits).
pub fn certify(b: &Built, r: &mut Report) -> Result<(), RunError> {
    let response = response_of(r);
    let lent = std::mem::replace(&mut r.kernel, b.set.nominal().clone());
    let policy = std::mem::take(&mut r.policy);
    // The certificate's own kernels go as soon as it is found (only its numbers are kept).
    let certify_with = |extra: crate::certify::KernelSource<'_>| {
        crate::certify::certify(
            &b.mdp,
            b.set.as_ref(),
            b.utility.as_ref(),
            &b.eval,
            &policy,
            &[extra],
        )
        .map(Found::from)
        .map_err(|e| b.error("(certificate)", e.to_string()))
    };
    let (found, kernel) = match &response {
        Some(resp) => {
            drop(lent);
            let again = || build_again(b, &policy, resp);
            let found = certify_with(crate::certify::KernelSource::Built(&again));
            (found, again())
        }
        None => {
            let on_pattern = kernel_on_set(b, &lent);
            let found = certify_with(crate::certify::KernelSource::Held(&on_pattern));
            drop(on_pattern);
            (found, lent)
        }
    };
    (r.policy, r.kernel) = (policy, kernel);
    let found = found?;
    give_back(r, response);
    add_certificate(b, r, found);
    Ok(())
}

/// What a report keeps of a certificate: its numbers, and what makes it unusable if anything.
struct Found {
    upper: f64,
    lower: f64,
    gap: f64,
    /// How the best bound was computed (`kernel: method`) and how its method ended.
    method: (String, Status),
    trouble: Option<String>,
}

impl From<crate::certify::Certificate> for Found {
    fn from(c: crate::certify::Certificate) -> Self {
        Found {
            upper: c.upper,
            lower: c.lower,
            gap: c.gap,
            method: c.bound_method,
            trouble: c.trouble,
        }
    }
}

/// [`evaluate`] and [`certify`] of a given policy (`rrl certify`): the evaluation's kernel is
/// the policy's worst and, for a linear utility, its values the robust values, so neither is
/// computed again (the worst case is `f` at that kernel). For a linear utility the worst
/// kernel is let go while the other kernels are bounded, and built again from the values it
/// responds to (the same bits): the peak holds one kernel besides the model's.
pub fn certify_policy(b: &Built, pi: Vec<f64>) -> Result<Report, RunError> {
    let mut r = guard_kernel(b, evaluate_unguarded(b, pi)?);
    r.command = Command::Certify;
    let response = response_of(&mut r);
    // The report lends its kernel to the certificate, which gives it back.
    let held = std::mem::replace(&mut r.kernel, b.set.nominal().clone());
    let worst = kernel_on_set(b, &held);
    drop(held);
    // The report's values are in the model's sense; the certificate works in the cost sense.
    let values: Option<Vec<f64>> = b
        .is_linear()
        .then_some(r.values.as_ref())
        .flatten()
        .map(|v| v.iter().map(|&x| b.mdp.to_model_sense(x)).collect());
    let c = crate::certify::certify_evaluated(
        &b.mdp,
        b.set.as_ref(),
        b.utility.as_ref(),
        &b.eval,
        &r.policy,
        crate::certify::Evaluated {
            kernel: worst,
            values: values.as_deref(),
            responds_to: response.as_ref().map(|k| &k.values[..]),
        },
        &[],
    )
    .map_err(|e| b.error("(certificate)", e.to_string()))?;
    drop(values);
    r.kernel = c.worst_kernel.clone();
    give_back(&mut r, response);
    add_certificate(b, &mut r, c.into());
    Ok(r)
}

/// The report's kernel response, if it still describes the report's kernel and policy.
fn response_of(r: &mut Report) -> Option<KernelResponse> {
    let k = r.kernel_response.take()?;
    (k.fingerprint == fingerprint(&r.kernel, &r.policy)).then_some(k)
}

/// A report's kernel again from its response (as [`policy_worst_case`] found it).
fn build_again(b: &Built, pi: &[f64], k: &KernelResponse) -> Kernel {
    linear_rmdp(b, k.nature).respond(pi, &k.values, &mut BellmanWorkspace::default())
}

/// Puts the response back with the kernel built again, which must be the kernel lent: if it
/// is not (which would be a bug, never an answer), the report is marked failed.
fn give_back(r: &mut Report, response: Option<KernelResponse>) {
    let Some(k) = response else { return };
    if k.fingerprint == fingerprint(&r.kernel, &r.policy) {
        r.kernel_response = Some(k);
    } else {
        r.status = Status::Failed;
        r.message = format!(
            "{}; failed: the worst kernel built again differs from the one found (internal error)",
            r.message
        );
    }
}

fn add_certificate(b: &Built, r: &mut Report, c: Found) {
    let (upper, _) = report(b, c.upper);
    let (lower, _) = report(b, c.lower);
    r.worst_case = upper;
    r.certificate = Some(Certificate {
        lower_bound: lower,
        gap: c.gap,
    });
    r.message = format!(
        "{}; certificate: worst case {upper:.9}, bound {lower:.9} ({}), gap {:.3e}",
        r.message, c.method.0, c.gap
    );
    let status = c.method.1;
    if status != Status::Converged {
        r.message = format!(
            "{}; the bound's method stopped before its own accuracy ({status:?}): the bound is valid, the gap wider than an exact bound's",
            r.message
        );
    }
    if let Some(t) = c.trouble {
        r.status = Status::Failed;
        r.message = format!("{}; certificate failed: {t}", r.message);
    }
}

/// A kernel on the set's pattern (shared, not copied, when it is already there).
fn kernel_on_set(b: &Built, k: &Kernel) -> Kernel {
    let pattern = b.set.pattern();
    if Arc::ptr_eq(k.pattern(), pattern) {
        return k.clone();
    }
    // Entries outside the set's pattern are dropped (the guard then reports the row).
    let (kp, v) = (k.pattern(), k.values());
    let mut out = vec![0.0; pattern.nnz()];
    for s in 0..kp.n_states().min(pattern.n_states()) {
        for a in 0..kp.n_actions().min(pattern.n_actions()) {
            for i in kp.row(s, a) {
                if let Some(j) = pattern.find(s, a, kp.cols()[i] as usize) {
                    out[j] = v[i];
                }
            }
        }
    }
    Kernel::new(pattern.clone(), out)
}

/// Marks a report failed when its kernel is not a member of the set (SPEC §3: every set
/// stays exact; a defect is a failure, never an answer).
fn guard_kernel(b: &Built, mut r: Report) -> Report {
    let xi = kernel_on_set(b, &r.kernel);
    if let Some(t) = crate::ambiguity::kernel_trouble(b.set.as_ref(), xi.values(), 1e-9) {
        r.status = Status::Failed;
        r.message = format!("{}; failed: the reported kernel is invalid: {t}", r.message);
    }
    r
}
