//! Lower bounds and certificates (SPEC §9).
//!
//! For a fixed kernel `ξ`, `min_π f(λ_{π,ξ})` is a convex program over the occupancy polytope
//! `{λ ≥ 0 : Σ_a λ(s',a) − γ Σ_{s,a} p(s'|s,a) λ(s,a) = m ρ(s')}` (`m = 1`, or `1 − γ` for
//! normalized occupancies), and it is at most the min-max value. Built-in utilities are solved
//! with clarabel (LP, exponential cones, quadratic objective); a utility without a conic form gets
//! Frank-Wolfe with the exact linear oracle, whose duality gap gives a valid bound. A certificate
//! pairs the worst case of a policy (upper bound) with the best such lower bound.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSolver, IPSolver, SolverStatus,
    SupportedConeT::{self, ExponentialConeT, NonnegativeConeT, ZeroConeT},
};

use crate::ambiguity::RectangularSet;
use crate::eval::{EvalError, EvalSettings, Evaluator};
use crate::model::{Kernel, Mdp, TransitionCost};
use crate::robust::{
    robust_evaluate, BellmanWorkspace, LinearEval, Nature, RobustEvalSettings, RobustMdp,
};
use crate::utility::{ConicForm, ConstraintForm, Linear, Shape, Utility};

mod dual;

/// Models with more states than this get no conic program: its sparse factorization fills in
/// (the occupancy constraints of a random model couple every state with every other), which
/// at 2,000 states takes 100 s and 1.4 GB and at 100,000 would need a dense state-by-state
/// block (80 GB). Above it a convex utility's bound comes from its Lagrangian dual (separable
/// utilities) or Frank-Wolfe, both linear in the model's size per step.
pub const CONIC_MAX_STATES: usize = 1_000;

/// Exact evaluations (two linear solves each) that the dual bound of a model above
/// [`CONIC_MAX_STATES`] may spend; Frank-Wolfe gets half as many iterations (an iteration
/// costs two evaluations and a policy iteration).
pub const SCALE_EVALUATIONS: usize = 100;

/// Why a bound could not be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CertifyError {
    #[error("the conic solver did not solve the lower-bound program: {status}")]
    /// The conic solver did not solve the lower-bound program: `status`.
    Conic {
        /// How it ended.
        status: String,
    },
    #[error(transparent)]
    /// An exact evaluation failed.
    Eval(#[from] EvalError),
}

/// `min_π f(λ_{π,ξ})` for one kernel.
#[derive(Clone, Debug)]
pub struct LowerBound {
    /// A valid lower bound (the conic solver's dual objective, or Frank-Wolfe's best gap bound).
    pub value: f64,
    /// `f` at the recovered policy (an upper estimate of the same minimum).
    pub primal: f64,
    /// The policy recovered from the optimal occupancy, `π(a|s) = λ(s,a)/λ(s)`.
    pub policy: Vec<f64>,
    /// The occupancy of the recovered policy.
    pub occupancy: Vec<f64>,
    /// `conic (solved)`, `conic (almost solved)` or `frank-wolfe (gap ...)`.
    pub method: String,
    /// `Converged` when the method reached its accuracy (Frank-Wolfe: its gap tolerance),
    /// `MaxIterations` when it ran out of iterations (the bound is still valid, only weaker).
    pub status: crate::solve::Status,
}

/// A small conic program: `min ½ Σ p_i x_i² + qᵀx + constant` s.t. `b − A x ∈ K`.
struct Program {
    n: usize,
    p_diag: Vec<f64>,
    q: Vec<f64>,
    constant: f64,
    rows: Vec<(Vec<(usize, f64)>, f64)>,
    cones: Vec<SupportedConeT<f64>>,
}

impl Program {
    fn var(&mut self) -> usize {
        self.n += 1;
        self.p_diag.push(0.0);
        self.q.push(0.0);
        self.n - 1
    }
    fn zero(&mut self, terms: Vec<(usize, f64)>, rhs: f64) {
        self.rows.push((terms, rhs));
        self.cones.push(ZeroConeT(1));
    }
    fn le(&mut self, terms: Vec<(usize, f64)>, rhs: f64) {
        self.rows.push((terms, rhs));
        self.cones.push(NonnegativeConeT(1));
    }
    /// `(u, v, w) = b − A x ∈ K_exp`, i.e. `v e^{u/v} ≤ w`.
    fn exp(
        &mut self,
        u: (Vec<(usize, f64)>, f64),
        v: (Vec<(usize, f64)>, f64),
        w: (Vec<(usize, f64)>, f64),
    ) {
        self.rows.extend([u, v, w]);
        self.cones.push(ExponentialConeT());
    }
    /// Adds `weight · x log(x / y)` for affine `x = Σ xs`, `y = Σ ys + y0` (relative entropy).
    fn rel_entropy(&mut self, weight: f64, xs: Vec<(usize, f64)>, ys: Vec<(usize, f64)>, y0: f64) {
        let t = self.var();
        self.q[t] += weight;
        let neg = |v: Vec<(usize, f64)>| v.into_iter().map(|(j, c)| (j, -c)).collect();
        self.exp((vec![(t, 1.0)], 0.0), (neg(xs), 0.0), (neg(ys), y0));
    }
    fn solve(self) -> Result<Solved, CertifyError> {
        let m = self.rows.len();
        let mut trip = std::collections::BTreeMap::<(usize, usize), f64>::new();
        let mut b = Vec::with_capacity(m);
        for (r, (terms, rhs)) in self.rows.iter().enumerate() {
            for &(j, v) in terms {
                *trip.entry((j, r)).or_insert(0.0) += v;
            }
            b.push(*rhs);
        }
        let (mut ii, mut jj, mut vv) = (Vec::new(), Vec::new(), Vec::new());
        for ((j, r), v) in trip {
            if v != 0.0 {
                ii.push(r);
                jj.push(j);
                vv.push(v);
            }
        }
        let a = CscMatrix::new_from_triplets(m, self.n, ii, jj, vv);
        let idx: Vec<usize> = (0..self.n).filter(|&i| self.p_diag[i] != 0.0).collect();
        let pv: Vec<f64> = idx.iter().map(|&i| self.p_diag[i]).collect();
        let p = CscMatrix::new_from_triplets(self.n, self.n, idx.clone(), idx, pv);
        let settings = DefaultSettings {
            verbose: false,
            tol_gap_abs: 1e-10,
            tol_gap_rel: 1e-10,
            tol_feas: 1e-10,
            max_iter: 400,
            // faer's supernodal sparse LDL: far faster than QDLDL on occupancy LPs of
            // thousands of states.
            direct_solve_method: "faer".to_string(),
            ..DefaultSettings::default()
        };
        let mut solver =
            DefaultSolver::new(&p, &self.q, &a, &b, &self.cones, settings).map_err(|e| {
                CertifyError::Conic {
                    status: format!("setup failed: {e:?}"),
                }
            })?;
        solver.solve();
        let sol = &solver.solution;
        Ok(Solved {
            x: sol.x.clone(),
            primal: sol.obj_val + self.constant,
            dual: sol.obj_val_dual + self.constant,
            status: sol.status,
            z: sol.z.clone(),
        })
    }
}

/// Adds `weight · f(λ)` for a conic form to the program (λ = variables `0..len`).
fn add_form(pr: &mut Program, form: &ConicForm, weight: f64, shape: Shape) -> Result<(), String> {
    let (ns, na) = (shape.n_states, shape.n_actions);
    let lam = |s: usize, a: usize| s * na + a;
    match form {
        ConicForm::Linear(c) => {
            for (k, &ck) in c.iter().enumerate() {
                pr.q[k] += weight * ck;
            }
        }
        ConicForm::StateEntropy => {
            for s in 0..ns {
                pr.rel_entropy(
                    weight,
                    (0..na).map(|a| (lam(s, a), 1.0)).collect(),
                    vec![],
                    1.0,
                );
            }
        }
        ConicForm::StateActionEntropy => {
            for k in 0..ns * na {
                pr.rel_entropy(weight, vec![(k, 1.0)], vec![], 1.0);
            }
        }
        ConicForm::KlImitation(e) => {
            for k in 0..ns * na {
                if e[k] > 0.0 {
                    pr.rel_entropy(weight, vec![(k, 1.0)], vec![], e[k]);
                } else {
                    pr.zero(vec![(k, 1.0)], 0.0);
                }
            }
        }
        ConicForm::Distance(t) => {
            for k in 0..ns * na {
                pr.p_diag[k] += weight;
                pr.q[k] -= weight * t[k];
                pr.constant += 0.5 * weight * t[k] * t[k];
            }
        }
        ConicForm::EntropyRegularized { cost, mu } => {
            for k in 0..ns * na {
                pr.q[k] += weight * cost[k];
            }
            for s in 0..ns {
                for a in 0..na {
                    let ys = (0..na).map(|b| (lam(s, b), 1.0)).collect();
                    pr.rel_entropy(weight * mu, vec![(lam(s, a), 1.0)], ys, 0.0);
                }
            }
        }
        ConicForm::Constrained {
            objective,
            constraints,
            mu,
            form,
        } => {
            for (k, &c) in objective.iter().enumerate() {
                pr.q[k] += weight * c;
            }
            for (c, tau) in constraints {
                match form {
                    ConstraintForm::LogBarrier => {
                        // −log(τ − ⟨c, λ⟩) ≤ t ⇔ (−t, 1, τ − ⟨c, λ⟩) ∈ K_exp.
                        let t = pr.var();
                        pr.q[t] += weight * mu;
                        let terms = c.iter().enumerate().map(|(k, &v)| (k, v)).collect();
                        pr.exp((vec![(t, 1.0)], 0.0), (vec![], 1.0), (terms, *tau));
                    }
                    ConstraintForm::QuadraticPenalty => {
                        // (μ/2) e² with e ≥ ⟨c, λ⟩ − τ, e ≥ 0.
                        let e = pr.var();
                        pr.p_diag[e] += weight * mu;
                        let mut terms: Vec<(usize, f64)> =
                            c.iter().enumerate().map(|(k, &v)| (k, v)).collect();
                        terms.push((e, -1.0));
                        pr.le(terms, *tau);
                        pr.le(vec![(e, -1.0)], 0.0);
                    }
                }
            }
        }
        ConicForm::Sum(terms) => {
            for (w, f) in terms {
                add_form(pr, f, weight * w, shape)?;
            }
        }
    }
    Ok(())
}

/// `π = λ/λ(s)` on the offered actions (uniform over them where `λ(s) = 0`).
fn policy_from(mdp: &Mdp, lambda: &[f64]) -> Vec<f64> {
    let na = mdp.n_actions();
    let mask = mdp.action_mask();
    let mut pi = mask.uniform(Shape::new(mdp.n_states(), na));
    for s in 0..mdp.n_states() {
        let ok = |a: usize| mdp.is_available(s, a);
        let row = &lambda[s * na..(s + 1) * na];
        let d: f64 = (0..na).filter(|&a| ok(a)).map(|a| row[a].max(0.0)).sum();
        if d > 1e-300 {
            for a in 0..na {
                pi[s * na + a] = if ok(a) { row[a].max(0.0) / d } else { 0.0 };
            }
        }
    }
    pi
}

/// The conic form of `utility` at `kernel`: its own, plus `⟨c_ξ, λ⟩` for its costs on
/// transitions (SPEC §1).
fn form_at(utility: &dyn Utility, kernel: &Kernel) -> Option<ConicForm> {
    let form = utility.conic_form()?;
    let Some(tc) = utility.transition_cost() else {
        return Some(form);
    };
    let p = kernel.pattern();
    let mut c = vec![0.0; p.n_states() * p.n_actions()];
    TransitionCost::expected(p, &tc.on_pattern(p), kernel.values(), &mut c);
    Some(ConicForm::Sum(vec![
        (1.0, form),
        (1.0, ConicForm::Linear(c)),
    ]))
}

/// The cost vector of a linear form (`Linear`, or sums of them).
fn linear_costs(form: &ConicForm) -> Option<Vec<f64>> {
    match form {
        ConicForm::Linear(c) => Some(c.clone()),
        ConicForm::Sum(parts) => {
            let mut total: Option<Vec<f64>> = None;
            for (w, f) in parts {
                let c = linear_costs(f)?;
                match &mut total {
                    None => total = Some(c.iter().map(|x| w * x).collect()),
                    Some(t) => t.iter_mut().zip(&c).for_each(|(t, x)| *t += w * x),
                }
            }
            total
        }
        _ => None,
    }
}

/// [`linear_costs`] of a form it consumes (a `Linear` form's own costs, not a copy), or the
/// form back when it is not linear.
fn into_linear_costs(form: ConicForm) -> Result<Vec<f64>, ConicForm> {
    match form {
        ConicForm::Linear(c) => Ok(c),
        form => linear_costs(&form).ok_or(form),
    }
}

/// For a linear utility `min_π ⟨c, λ_{π,ξ}⟩` is an MDP at the kernel `ξ`: solved exactly by
/// partial policy iteration, it gives the bound `m (ρᵀv − ε)` with `ε` the solve's guaranteed
/// value error (no conic program; linear in the model's size). `None` where the solve does not
/// converge (the caller falls back to the conic program).
fn mdp_bound(
    mdp: &Mdp,
    kernel: &Kernel,
    utility: &dyn Utility,
    eval: &EvalSettings,
    cost: Vec<f64>,
    mass: f64,
) -> Result<Option<LowerBound>, CertifyError> {
    use crate::solve::robust_dp::{self, DpMethod, DpSettings};
    let scale = cost.iter().fold(1.0f64, |m, c| m.max(c.abs())) / (1.0 - mdp.gamma());
    let set = crate::ambiguity::NoAmbiguity::new(kernel.clone());
    let rm = RobustMdp::with_costs(mdp, &set, Nature::Adversarial, cost, None);
    let Ok(r) = robust_dp::solve(
        rm,
        DpSettings {
            method: DpMethod::PartialPolicyIteration,
            tolerance: 1e-11 * scale,
            ..DpSettings::default()
        },
    ) else {
        return Ok(None);
    };
    if r.status != crate::solve::Status::Converged {
        return Ok(None);
    }
    // ρᵀv in the internal (cost) sense.
    let v_rho = mdp.to_model_sense(r.objective);
    let shape = Shape::new(mdp.n_states(), mdp.n_actions());
    let (objective, occupancy) = Evaluator::new(shape, eval.clone()).objective(
        mdp.gamma(),
        mdp.initial(),
        kernel,
        &r.policy,
        utility,
    )?;
    Ok(Some(LowerBound {
        value: (mass * (v_rho - r.error_bound)).min(objective),
        primal: objective,
        policy: r.policy,
        occupancy,
        method: "policy iteration (exact MDP at the kernel)".into(),
        status: crate::solve::Status::Converged,
    }))
}

/// `min_π f(λ_{π,ξ})` for the kernel `kernel` (on any pattern): an exact MDP solve for a linear
/// utility; up to [`CONIC_MAX_STATES`] states the conic program, above it the Lagrangian dual
/// fed by mirror descent (separable utilities: state or state-action entropy, KL imitation,
/// distance, each with linear terms) or else Frank-Wolfe, each within [`SCALE_EVALUATIONS`];
/// Frank-Wolfe for a utility without a conic form.
pub fn lower_bound(
    mdp: &Mdp,
    kernel: &Kernel,
    utility: &dyn Utility,
    eval: &EvalSettings,
) -> Result<LowerBound, CertifyError> {
    let Some(form) = form_at(utility, kernel) else {
        return frank_wolfe(mdp, kernel, utility, eval, 1e-9, 10_000);
    };
    let mass = eval.occupancy.scale(mdp.gamma());
    // A linear form gives its costs to the exact MDP solve (the form is not kept beside it),
    // and is formed again for the conic program if that solve does not converge.
    let form = match into_linear_costs(form) {
        Ok(c) => match mdp_bound(mdp, kernel, utility, eval, c, mass)? {
            Some(b) => return Ok(b),
            None => match form_at(utility, kernel) {
                Some(form) => form,
                None => return frank_wolfe(mdp, kernel, utility, eval, 1e-9, 10_000),
            },
        },
        Err(form) => form,
    };
    if mdp.n_states() > CONIC_MAX_STATES {
        let len = mdp.n_states() * mdp.n_actions();
        return match dual::Separable::of(&form, len) {
            Some(sep) => {
                dual::mirror_descent(mdp, kernel, utility, eval, &sep, 1e-8, SCALE_EVALUATIONS)
            }
            None => frank_wolfe(mdp, kernel, utility, eval, 1e-9, SCALE_EVALUATIONS / 2),
        };
    }
    conic_bound(mdp, kernel, utility, eval, &form)
}

/// `min_π f(λ_{π,ξ})` as a conic program over the occupancy polytope (clarabel).
fn conic_bound(
    mdp: &Mdp,
    kernel: &Kernel,
    utility: &dyn Utility,
    eval: &EvalSettings,
    form: &ConicForm,
) -> Result<LowerBound, CertifyError> {
    let shape = Shape::new(mdp.n_states(), mdp.n_actions());
    let g = mdp.gamma();
    let Solved {
        x,
        primal,
        dual,
        status,
        ..
    } = conic_program(mdp, kernel, eval, form)?;
    let method = match status {
        SolverStatus::Solved => "conic (solved)",
        SolverStatus::AlmostSolved => "conic (almost solved)",
        other => {
            return Err(CertifyError::Conic {
                status: format!("{other:?}"),
            })
        }
    };
    let policy = policy_from(mdp, &x[..shape.len()]);
    let mut ev = Evaluator::new(shape, eval.clone());
    let e = ev.evaluate(g, mdp.initial(), kernel, &policy, utility)?;
    Ok(LowerBound {
        value: dual.min(primal).min(e.objective),
        primal: e.objective,
        policy,
        occupancy: e.occupancy.clone(),
        method: method.into(),
        status: crate::solve::Status::Converged,
    })
}

/// What clarabel returned for the occupancy program: the variables (`λ` first), the primal
/// and dual objectives, the status and the multipliers of the rows (the flow rows first, one
/// per state).
struct Solved {
    x: Vec<f64>,
    primal: f64,
    dual: f64,
    status: SolverStatus,
    #[cfg_attr(not(test), allow(dead_code))]
    z: Vec<f64>,
}

/// The conic program of `min f(λ)` over the occupancy polytope of `kernel`, solved.
fn conic_program(
    mdp: &Mdp,
    kernel: &Kernel,
    eval: &EvalSettings,
    form: &ConicForm,
) -> Result<Solved, CertifyError> {
    let shape = Shape::new(mdp.n_states(), mdp.n_actions());
    let (ns, na) = (shape.n_states, shape.n_actions);
    let g = mdp.gamma();
    let mass = eval.occupancy.scale(g);
    let mut pr = Program {
        n: ns * na,
        p_diag: vec![0.0; ns * na],
        q: vec![0.0; ns * na],
        constant: 0.0,
        rows: Vec::new(),
        cones: Vec::new(),
    };
    // Flow: Σ_a λ(s',a) − γ Σ p(s'|s,a) λ(s,a) = m ρ(s').
    let p = kernel.pattern();
    let mut flow: Vec<Vec<(usize, f64)>> = (0..ns)
        .map(|s| (0..na).map(|a| (s * na + a, 1.0)).collect())
        .collect();
    for s in 0..ns {
        for a in 0..na {
            for k in p.row(s, a) {
                flow[p.cols()[k] as usize].push((s * na + a, -g * kernel.values()[k]));
            }
        }
    }
    for (s, terms) in flow.into_iter().enumerate() {
        pr.zero(terms, mass * mdp.initial()[s]);
    }
    for k in 0..ns * na {
        if mdp.is_available(k / na, k % na) {
            pr.le(vec![(k, -1.0)], 0.0);
        } else {
            pr.zero(vec![(k, 1.0)], 0.0);
        }
    }
    add_form(&mut pr, form, 1.0, shape).map_err(|status| CertifyError::Conic { status })?;
    pr.solve()
}

/// Frank-Wolfe on the occupancy polytope of `kernel`: the linear oracle is an MDP solve with
/// cost `∇f(λ)`; `f(λ) + ⟨∇f(λ), λ_oracle − λ⟩ ≤ min f` for convex `f`, the bound returned.
pub fn frank_wolfe(
    mdp: &Mdp,
    kernel: &Kernel,
    utility: &dyn Utility,
    eval: &EvalSettings,
    tolerance: f64,
    max_iterations: usize,
) -> Result<LowerBound, CertifyError> {
    let shape = Shape::new(mdp.n_states(), mdp.n_actions());
    let mut ev = Evaluator::new(shape, eval.clone());
    let mut pi = mdp.action_mask().uniform(shape);
    let mut lam = ev
        .evaluate(mdp.gamma(), mdp.initial(), kernel, &pi, utility)?
        .occupancy
        .clone();
    let mut best_lower = f64::NEG_INFINITY;
    let mut gap = f64::INFINITY;
    let mut f = 0.0;
    let mut status = crate::solve::Status::MaxIterations;
    for k in 0..max_iterations {
        let e = ev.evaluate(
            mdp.gamma(),
            mdp.initial(),
            kernel,
            &policy_from(mdp, &lam),
            utility,
        )?;
        f = e.objective;
        let r = e.pseudo_cost.clone();
        // Oracle: the occupancy of the optimal deterministic policy for cost r under `kernel`.
        let (vertex, exact) = best_response(mdp, kernel, &r, eval)?;
        let lin = Linear::new(r.clone());
        let lv = ev
            .evaluate(mdp.gamma(), mdp.initial(), kernel, &vertex, &lin)?
            .occupancy
            .clone();
        let dir: f64 = r
            .iter()
            .zip(lv.iter().zip(&lam))
            .map(|(g, (a, b))| g * (a - b))
            .sum();
        gap = -dir;
        // The bound needs the oracle's exact minimizer.
        if exact == crate::solve::Status::Converged {
            best_lower = best_lower.max(f + dir);
        }
        if gap <= tolerance * f.abs().max(1.0) {
            status = exact;
            break;
        }
        // 2/(k+3): never a full step, so the iterate keeps the uniform start's support.
        let step = 2.0 / (k as f64 + 3.0);
        for (l, v) in lam.iter_mut().zip(&lv) {
            *l += step * (v - *l);
        }
        pi = policy_from(mdp, &lam);
    }
    let e = ev.evaluate(mdp.gamma(), mdp.initial(), kernel, &pi, utility)?;
    Ok(LowerBound {
        value: best_lower.min(f),
        primal: e.objective,
        policy: pi,
        occupancy: e.occupancy.clone(),
        method: format!("frank-wolfe (gap {gap:.2e})"),
        status,
    })
}

/// The optimal deterministic policy for cost `r` under a fixed kernel: policy iteration with
/// exact linear solves (finite; `Converged` when the greedy policy repeats, `MaxIterations`
/// if it did not within 10,000 steps).
fn best_response(
    mdp: &Mdp,
    kernel: &Kernel,
    r: &[f64],
    eval: &EvalSettings,
) -> Result<(Vec<f64>, crate::solve::Status), CertifyError> {
    let m = mdp
        .with_cost(r.to_vec())
        .expect("cost has the model's shape");
    let set = crate::ambiguity::NoAmbiguity::new(kernel.clone());
    let rm = RobustMdp::new(&m, &set, Nature::Adversarial);
    let (ns, na) = (m.n_states(), m.n_actions());
    let mut v = vec![0.0; ns];
    let mut tv = vec![0.0; ns];
    let mut pi = vec![0.0; ns * na];
    let mut prev = vec![f64::NAN; ns * na];
    let mut xi = kernel.values().to_vec();
    let mut ws = BellmanWorkspace::default();
    let mut lin = LinearEval::new(eval.linear.clone());
    for _ in 0..10_000 {
        rm.bellman_optimal(&v, &mut tv, &mut pi, &mut xi, &mut ws);
        if pi == prev {
            return Ok((pi, crate::solve::Status::Converged));
        }
        rm.evaluate_fixed(&pi, kernel.values(), &mut v, &mut lin)?;
        prev.copy_from_slice(&pi);
    }
    Ok((pi, crate::solve::Status::MaxIterations))
}

/// Upper bound, lower bound and gap for a policy (SPEC §9).
#[derive(Clone, Debug)]
pub struct Certificate {
    /// `Φ(π)`, the worst case of the policy (internal cost sense).
    pub upper: f64,
    /// `max` over the kernels tried of `min_π f(λ_{π,ξ})`.
    pub lower: f64,
    /// `upper − lower` (≥ 0).
    pub gap: f64,
    /// The worst kernel found for the policy.
    pub worst_kernel: Kernel,
    /// The kernel that gave the lower bound, and the best response to it.
    pub bound_kernel: Kernel,
    /// The best response to the bound kernel.
    pub bound_policy: Vec<f64>,
    /// How each kernel's bound was computed, with its value.
    pub bounds: Vec<(String, f64)>,
    /// How the best bound was computed (its entry of `bounds`) and whether its method reached
    /// its accuracy: a bound that did not is still valid, only weaker than the kernel's
    /// minimum.
    pub bound_method: (String, crate::solve::Status),
    /// What makes the certificate unusable, if anything: a kernel outside the set or a gap
    /// negative beyond the solvers' tolerance (`GAP_TOLERANCE` relative). Callers report such a
    /// certificate as a failure, never as an answer.
    pub trouble: Option<String>,
}

/// How negative a gap may be (relative to `max(1, |upper|)`) before it signals an error
/// rather than the conic solver's accuracy.
pub const GAP_TOLERANCE: f64 = 1e-7;

/// A kernel to bound besides those [`certify`] finds itself: held, or built when it is
/// needed (e.g. nature's response to known values: one sweep, the same bits), so that it need
/// not stay alive while the other kernels are bounded. On the set's pattern.
#[derive(Clone, Copy)]
pub enum KernelSource<'a> {
    /// The kernel itself.
    Held(&'a Kernel),
    /// Builds the kernel (the same one each call).
    Built(&'a dyn Fn() -> Kernel),
}

impl KernelSource<'_> {
    fn get(&self) -> Kernel {
        match self {
            KernelSource::Held(k) => (*k).clone(),
            KernelSource::Built(f) => f(),
        }
    }
}

/// Which kernel gave the best bound so far: kept, or found again at the end.
enum Kept {
    Kernel(Kernel),
    /// The policy's worst kernel (which the certificate holds anyway).
    Worst,
    /// Extra kernel `i`, built again.
    Extra(usize),
}

/// The best bound so far: its value, its kernel, the best response to it, its label and its
/// method's status.
type Best = (f64, Kept, Vec<f64>, (String, crate::solve::Status));

/// The lower bounds at candidate kernels, each kernel bounded in turn: the best one is kept
/// (or how to find it again), the others go once their bound is known (a kernel-length array
/// each), so that kernels may be let go while the others are bounded.
struct Candidates<'a> {
    mdp: &'a Mdp,
    utility: &'a dyn Utility,
    eval: &'a EvalSettings,
    best: Option<Best>,
    bounds: Vec<(String, f64)>,
}

impl Candidates<'_> {
    fn consider(&mut self, name: &str, k: Kernel) -> Result<(), CertifyError> {
        self.bound(name, &k, || Kept::Kernel(k.clone()))
    }

    /// Bounds `k`, kept as `keep()` if its bound is the best so far.
    fn bound(
        &mut self,
        name: &str,
        k: &Kernel,
        keep: impl FnOnce() -> Kept,
    ) -> Result<(), CertifyError> {
        let lb = lower_bound(self.mdp, k, self.utility, self.eval)?;
        let label = format!("{name}: {}", lb.method);
        self.bounds.push((label.clone(), lb.value));
        if self.best.as_ref().is_none_or(|b| lb.value > b.0) {
            self.best = Some((lb.value, keep(), lb.policy, (label, lb.status)));
        }
        Ok(())
    }

    /// Candidate `j`'s bound again, under another name (it cannot be a strictly better one).
    fn repeat(&mut self, j: usize, name: &str) {
        let (label, value) = self.bounds[j].clone();
        self.bounds.push((format!("{name}: as {label}"), value));
    }
}

/// Certifies `pi`: the worst case by robust evaluation, and lower bounds at the nominal kernel,
/// the worst kernel of `pi`, the saddle kernel of one robust Bellman step at the policy's
/// robust values (linear utility), and any `extra` kernels (e.g. an algorithm's own iterate).
/// A worst kernel that an oracle gave is let go while the other kernels are bounded, and built
/// again from its [`crate::robust::Response`].
pub fn certify(
    mdp: &Mdp,
    set: &dyn RectangularSet,
    utility: &dyn Utility,
    eval: &EvalSettings,
    pi: &[f64],
    extra: &[KernelSource<'_>],
) -> Result<Certificate, CertifyError> {
    // Only the worst case and how to build its kernel again are kept (the rest goes now).
    let crate::robust::RobustEvaluation {
        value,
        kernel,
        response,
        ..
    } = robust_evaluate(
        mdp,
        set,
        utility,
        pi,
        &RobustEvalSettings {
            eval: eval.clone(),
            ..RobustEvalSettings::default()
        },
    )?;
    let rebuild = response.map(|mut r| {
        // A response at the utility's own costs (a linear utility's) does not keep a copy.
        let own = utility
            .linear_cost()
            .filter(|c| crate::robust::same_bits(c, &r.cost));
        if own.is_some() {
            r.cost = Vec::new();
        }
        move || {
            r.kernel_at(
                own.unwrap_or(&r.cost),
                mdp,
                set,
                utility.transition_cost(),
                pi,
            )
        }
    });
    certify_at(
        mdp,
        set,
        utility,
        eval,
        pi,
        (value, kernel),
        None,
        rebuild.as_ref().map(|f| f as &dyn Fn() -> Kernel),
        extra,
    )
}

/// A policy's worst case already found by a robust evaluation (`rrl evaluate`'s), for
/// [`certify_evaluated`].
#[derive(Clone, Debug)]
pub struct Evaluated<'a> {
    /// The policy's worst kernel, on the set's pattern; it comes back as the certificate's
    /// [`Certificate::worst_kernel`].
    pub kernel: Kernel,
    /// For a linear utility, the policy's robust values under it (internal cost sense), from
    /// which the saddle kernel is found; `None` computes them.
    pub values: Option<&'a [f64]>,
    /// For a linear utility, the values the kernel is nature's response to
    /// ([`crate::robust::PolicyValues::responds_to`]). With them the kernel is let go (when
    /// nothing else holds it) while the other kernels are bounded and built again afterwards
    /// (one sweep, the same bits), so that no bound's solve runs beside two kernel-length
    /// arrays. `None` keeps the kernel throughout.
    pub responds_to: Option<&'a [f64]>,
}

/// [`certify`] for a policy whose robust evaluation is known: the worst case is `f` at the
/// given worst kernel (one exact evaluation) instead of a second robust evaluation, and the
/// saddle kernel is found from the given robust values. The caller vouches that the kernel is
/// the policy's worst (a kernel that is not makes the upper bound, and so the gap, too small;
/// a kernel outside the set is reported as `trouble`).
pub fn certify_evaluated(
    mdp: &Mdp,
    set: &dyn RectangularSet,
    utility: &dyn Utility,
    eval: &EvalSettings,
    pi: &[f64],
    worst: Evaluated<'_>,
    extra: &[KernelSource<'_>],
) -> Result<Certificate, CertifyError> {
    let shape = Shape::new(mdp.n_states(), mdp.n_actions());
    let (value, _) = Evaluator::new(shape, eval.clone()).objective(
        mdp.gamma(),
        mdp.initial(),
        &worst.kernel,
        pi,
        utility,
    )?;
    // Nature's response again, as `rrl evaluate`'s robust evaluation found it (its costs).
    let rebuild = match (worst.responds_to, utility.linear_cost()) {
        (Some(v), Some(c)) => {
            Some(move || crate::robust::respond_with(mdp, set, c, utility.transition_cost(), pi, v))
        }
        _ => None,
    };
    certify_at(
        mdp,
        set,
        utility,
        eval,
        pi,
        (value, worst.kernel),
        worst.values,
        rebuild.as_ref().map(|f| f as &dyn Fn() -> Kernel),
        extra,
    )
}

/// For a linear utility, the saddle kernel at the robust values of `pi` (from `values` when
/// known, internal cost sense): each state's robust choice of one Bellman step against them, a
/// candidate for a lower bound. `None` for other utilities.
pub fn saddle_kernel(
    mdp: &Mdp,
    set: &dyn RectangularSet,
    utility: &dyn Utility,
    eval: &EvalSettings,
    pi: &[f64],
    values: Option<&[f64]>,
) -> Result<Option<Kernel>, CertifyError> {
    let Some(c) = utility.linear_cost() else {
        return Ok(None);
    };
    let tc = utility.transition_cost();
    let rm = RobustMdp::with_costs(mdp, set, Nature::Adversarial, c.to_vec(), tc);
    let (v, mut saddle) = match values {
        // The sweep below writes every state's rows: the buffer's start does not matter.
        Some(v) => (v.to_vec(), vec![0.0; set.pattern().nnz()]),
        None => {
            let top = |c: &[f64]| c.iter().fold(1.0f64, |a, x| a.max(x.abs()));
            let scale = (top(c) + tc.map_or(0.0, |t| top(t.values()))) / (1.0 - mdp.gamma());
            let pv = rm.policy_values(
                pi,
                1e-13 * scale,
                10_000,
                &mut BellmanWorkspace::default(),
                &mut LinearEval::new(eval.linear.clone()),
            )?;
            (pv.values, pv.kernel.into_values())
        }
    };
    let (ns, na) = (mdp.n_states(), mdp.n_actions());
    let mut tv = vec![0.0; ns];
    let mut pol = vec![0.0; ns * na];
    // The sweep writes every state's rows: the policy's worst kernel is only its start.
    rm.bellman_optimal(
        &v,
        &mut tv,
        &mut pol,
        &mut saddle,
        &mut BellmanWorkspace::default(),
    );
    Ok(Some(Kernel::new(set.pattern().clone(), saddle)))
}

/// The bounds of [`certify`] for the worst case `(value, kernel)` of `pi`, with its robust
/// values when known (linear utility). With `rebuild` (which gives the worst kernel again,
/// the same bits), the worst kernel is let go once it is bounded, and built again at the end.
#[allow(clippy::too_many_arguments)]
fn certify_at(
    mdp: &Mdp,
    set: &dyn RectangularSet,
    utility: &dyn Utility,
    eval: &EvalSettings,
    pi: &[f64],
    (upper, worst): (f64, Kernel),
    values: Option<&[f64]>,
    rebuild: Option<&dyn Fn() -> Kernel>,
    extra: &[KernelSource<'_>],
) -> Result<Certificate, CertifyError> {
    let mut cands = Candidates {
        mdp,
        utility,
        eval,
        best: None,
        bounds: Vec::new(),
    };
    cands.consider("nominal", set.nominal().clone())?;
    cands.bound("worst-for-policy", &worst, || Kept::Worst)?;
    // What needs the worst kernel itself: its validity, and extra kernels already bounded
    // (a result's worst kernel is often the evaluation's own), which keep their bound: the
    // same program at the same kernel.
    let invalid = crate::ambiguity::kernel_trouble(set, worst.values(), 1e-9);
    let known: Vec<Option<usize>> = extra
        .iter()
        .map(|x| {
            let x = x.get();
            [set.nominal().values(), worst.values()]
                .iter()
                .position(|v| *v == x.values())
        })
        .collect();
    // Held (`Ok`), or let go and built again at the end (`Err`).
    let worst = match rebuild {
        Some(rebuild) => {
            drop(worst);
            Err(rebuild)
        }
        None => Ok(worst),
    };
    if let Some(saddle) = saddle_kernel(mdp, set, utility, eval, pi, values)? {
        cands.consider("saddle-at-policy-values", saddle)?;
    }
    for (i, x) in extra.iter().enumerate() {
        match (known[i], x) {
            (Some(j), _) => cands.repeat(j, &format!("extra-{i}")),
            (None, KernelSource::Held(k)) => cands.consider(&format!("extra-{i}"), (*k).clone())?,
            (None, KernelSource::Built(_)) => {
                cands.bound(&format!("extra-{i}"), &x.get(), || Kept::Extra(i))?
            }
        }
    }
    let Candidates { best, bounds, .. } = cands;
    let worst = worst.unwrap_or_else(|rebuild| rebuild());
    let (lower, bound_kernel, bound_policy, bound_method) =
        best.expect("at least the nominal kernel");
    let bound_kernel = match bound_kernel {
        Kept::Kernel(k) => k,
        Kept::Worst => worst.clone(),
        Kept::Extra(i) => extra[i].get(),
    };
    let gap = upper - lower;
    let trouble = invalid
        .map(|t| format!("the worst kernel found is invalid: {t}"))
        .or_else(|| {
            (gap < -GAP_TOLERANCE * upper.abs().max(1.0) || gap.is_nan()).then(|| {
                format!(
                    "the gap {gap:e} is negative beyond the solvers' tolerance (worst case {upper:e}, bound {lower:e}): the worst case is under-estimated or a bound is wrong"
                )
            })
        });
    Ok(Certificate {
        upper,
        lower,
        gap,
        worst_kernel: worst,
        bound_kernel,
        bound_policy,
        bounds,
        bound_method,
        trouble,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::OccupancyMode;
    use crate::model::{domains, generators};

    /// The exact-MDP bound of a linear utility equals the LP that clarabel solves over the
    /// occupancy polytope, on a cost model and a reward model (RiverSwim), both conventions.
    #[test]
    fn linear_bounds_by_policy_iteration_equal_the_lp() {
        let models = [
            generators::garnet(30, 3, 4, 0.95, 3),
            domains::river_swim(6, 0.9).unwrap(),
        ];
        for mdp in &models {
            let u = Linear::new(mdp.cost().to_vec());
            for occupancy in [OccupancyMode::Unnormalized, OccupancyMode::Normalized] {
                let eval = EvalSettings {
                    occupancy,
                    ..EvalSettings::default()
                };
                let dp = lower_bound(mdp, mdp.kernel(), &u, &eval).unwrap();
                assert!(dp.method.starts_with("policy iteration"), "{}", dp.method);
                let form = form_at(&u, mdp.kernel()).unwrap();
                let lp = conic_bound(mdp, mdp.kernel(), &u, &eval, &form).unwrap();
                let scale = lp.primal.abs().max(1.0);
                assert!(
                    (dp.value - lp.value).abs() <= 1e-7 * scale
                        && (dp.primal - lp.primal).abs() <= 1e-7 * scale,
                    "{occupancy:?}: policy iteration {} / {} vs LP {} / {}",
                    dp.value,
                    dp.primal,
                    lp.value,
                    lp.primal
                );
                assert!(dp.value <= dp.primal);
            }
        }
    }

    /// Above [`CONIC_MAX_STATES`] a convex utility's bound comes from its Lagrangian dual: a
    /// valid bound on the conic program's optimum (solved here all the same), within the
    /// bound's own gap of it.
    #[test]
    fn above_the_conic_limit_the_dual_bounds_the_conic_optimum() {
        let mdp = generators::garnet(CONIC_MAX_STATES + 1, 2, 3, 0.9, 4);
        let u = crate::utility::StateEntropy;
        let eval = EvalSettings::default();
        let lb = lower_bound(&mdp, mdp.kernel(), &u, &eval).unwrap();
        assert!(lb.method.starts_with("lagrangian dual"), "{}", lb.method);
        let form = form_at(&u, mdp.kernel()).unwrap();
        let conic = conic_bound(&mdp, mdp.kernel(), &u, &eval, &form).unwrap();
        let scale = conic.primal.abs().max(1.0);
        assert!(
            lb.value <= conic.primal + 1e-9 * scale
                && lb.primal >= conic.value - 1e-9 * scale
                && conic.value - lb.value <= lb.primal - lb.value + 1e-9 * scale,
            "{}: dual {} / {}, conic {} / {}",
            lb.method,
            lb.value,
            lb.primal,
            conic.value,
            conic.primal
        );
    }
}
