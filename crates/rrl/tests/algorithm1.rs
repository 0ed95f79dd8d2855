//! Algorithm 1 (SPEC §7): the exact mode's decrease on the preset, bit-identical runs on 1 and 2
//! threads, and sampled runs that track the exact one when batches are large.

mod common;

use std::sync::Arc;

use rrl::ambiguity::{AmbiguitySet, L2Ball, Radius, Support};
use rrl::eval::{EvalSettings, Problem};
use rrl::kernel::DirectKernel;
use rrl::policy::{Direct, PolicyParameterization};
use rrl::preset::PaperAppendixA;
use rrl::solve::algorithm1::{
    Algorithm1, Algorithm1Result, Algorithm1Settings, GradientMode, Group,
};
use rrl::solve::{run, History, IterRecord, Limits};
use rrl::utility::{Linear, Shape, StateEntropy, Sum, Utility};

fn solve(
    problem: &Problem,
    set: &dyn AmbiguitySet,
    s: Algorithm1Settings,
    theta0: Vec<f64>,
    xi0: Vec<f64>,
) -> (Algorithm1Result, Vec<IterRecord>) {
    let alg = Algorithm1::new(problem, set, s, theta0, xi0).unwrap();
    let mut h = History::default();
    let r = run(alg, &mut [&mut h], Limits::default()).unwrap();
    (r, h.0)
}

fn total(r: &IterRecord) -> f64 {
    r.grad_map_theta.hypot(r.grad_map_xi)
}

#[test]
fn exact_mode_on_the_preset_lowers_the_gradient_mapping_fivefold() {
    let p = PaperAppendixA::new().exact();
    let (res, h) = solve(
        &p.problem,
        &p.set,
        p.settings.clone(),
        p.theta0.clone(),
        p.xi0.clone(),
    );
    assert_eq!(h.len(), 1 + 200 + 300);
    let (first, last) = (total(&h[0]), total(h.last().unwrap()));
    assert!(first / last >= 5.0, "first {first:e}, last {last:e}");
    assert_eq!(res.samples, 0);
    // The worst kernel stays in the set, the policy in the simplex.
    assert!(p.set.contains(&res.xi, 1e-9));
    for row in res.policy.chunks(5) {
        assert!((row.iter().sum::<f64>() - 1.0).abs() < 1e-12 && row.iter().all(|&x| x >= 0.0));
    }
}

#[test]
fn same_seed_is_bit_identical_on_one_and_two_threads() {
    // Batches large enough to take the parallel path.
    let p = PaperAppendixA::new().quick().with_batch(600);
    let mut s = p.settings.clone();
    s.k = 4;
    s.k2 = 4;
    s.seed = 42;
    let go = |threads: usize, s: &Algorithm1Settings| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            solve(
                &p.problem,
                &p.set,
                s.clone(),
                p.theta0.clone(),
                p.xi0.clone(),
            )
        })
    };
    let (r1, h1) = go(1, &s);
    let (r2, h2) = go(2, &s);
    assert_eq!(r1.samples, 8 * 26 * 2 * 600 * 100);
    assert_eq!(r1.theta, r2.theta);
    assert_eq!(r1.xi, r2.xi);
    for (a, b) in h1.iter().zip(&h2) {
        assert_eq!(
            (a.phase, a.iteration, a.samples),
            (b.phase, b.iteration, b.samples)
        );
        assert_eq!(a.objective.to_bits(), b.objective.to_bits());
        assert_eq!(a.grad_map_theta.to_bits(), b.grad_map_theta.to_bits());
        assert_eq!(a.grad_map_xi.to_bits(), b.grad_map_xi.to_bits());
    }
    // Another seed gives another run.
    s.seed = 43;
    let (r3, _) = go(2, &s);
    assert_ne!(r3.xi, r1.xi);
    // The other estimators too (model-based: counts, plug-in solves and the moving average).
    for estimator in [
        rrl::solve::algorithm1::Estimator::Baseline,
        rrl::solve::algorithm1::Estimator::ModelBased,
    ] {
        s.estimator = estimator;
        s.ema = 0.2;
        let (a, _) = go(1, &s);
        let (b, _) = go(2, &s);
        assert_eq!(a.theta, b.theta, "{estimator:?}");
        assert_eq!(a.xi, b.xi, "{estimator:?}");
        assert_ne!(a.xi, r3.xi, "{estimator:?}");
    }
    // Small batches of three and six groups of trajectories (the helper thread folds the
    // first half of a gradient batch's groups, this thread the rest) give the same bits too.
    for batch in [20, 44] {
        let p = PaperAppendixA::new().quick().with_batch(batch);
        let mut s = p.settings.clone();
        (s.k, s.k2, s.seed) = (3, 3, 9);
        let go = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let (r, h) = solve(
                    &p.problem,
                    &p.set,
                    s.clone(),
                    p.theta0.clone(),
                    p.xi0.clone(),
                );
                let log: Vec<_> = h
                    .iter()
                    .map(|a| (a.objective.to_bits(), a.samples))
                    .collect();
                (r.theta, r.xi, log)
            })
        };
        assert_eq!(go(1), go(2), "batch {batch}");
    }
}

/// A small problem where the kernel gradient's signal is strong: 4 states, 2 actions,
/// state entropy plus a spread of costs, `s-rect-l2` radius 0.1.
fn small_problem() -> (Problem, L2Ball, Vec<f64>, Vec<f64>) {
    let mdp = common::random_mdp(3, 4, 2, 0.8);
    let shape = Shape::new(4, 2);
    let set = L2Ball::s_rect(mdp.kernel(), &Radius::Scalar(0.1), Support::Nominal, 0.0).unwrap();
    let cost: Vec<f64> = (0..8).map(|i| (i % 4) as f64 * 1.5).collect();
    let u: Arc<dyn Utility> = Arc::new(
        Sum::new(vec![
            (1.0, Box::new(StateEntropy) as Box<dyn Utility>),
            (1.0, Box::new(Linear::new(cost))),
        ])
        .unwrap(),
    );
    let pol = Arc::new(Direct::new(shape, 0.0));
    let theta0 = pol.uniform();
    let prob = Problem::new(
        &mdp,
        u,
        pol,
        Arc::new(DirectKernel::new(set.pattern().clone())),
        EvalSettings::default(),
    );
    let xi0 = set.nominal().values().to_vec();
    (prob, set, theta0, xi0)
}

#[test]
fn large_batches_track_the_exact_run() {
    let (prob, set, theta0, xi0) = small_problem();
    let base = Algorithm1Settings {
        k: 15,
        t: 5,
        alpha: 0.01,
        beta: 0.01,
        k2: 10,
        t2: 5,
        a: 0.01,
        b: 0.01,
        l_xixi: 1.0,
        ..Default::default()
    };
    let (_, exact) = solve(
        &prob,
        &set,
        Algorithm1Settings {
            mode: GradientMode::Exact,
            ..base.clone()
        },
        theta0.clone(),
        xi0.clone(),
    );
    let deviation = |m: usize| {
        let s = Algorithm1Settings {
            groups: [Group::uniform(m, 60); 4],
            seed: 5,
            ..base.clone()
        };
        let (_, h) = solve(&prob, &set, s, theta0.clone(), xi0.clone());
        h.iter()
            .zip(&exact)
            .map(|(a, b)| (a.objective - b.objective).abs())
            .fold(0.0, f64::max)
    };
    let range = exact
        .iter()
        .map(|r| r.objective)
        .fold(f64::NEG_INFINITY, f64::max)
        - exact
            .iter()
            .map(|r| r.objective)
            .fold(f64::INFINITY, f64::min);
    let (small, large) = (deviation(10), deviation(4000));
    eprintln!(
        "exact F range {range:e}; max |F_sampled − F_exact|: m=10 {small:e}, m=4000 {large:e}"
    );
    assert!(
        large < 0.1 * range,
        "m = 4000 deviates by {large:e} (exact range {range:e})"
    );
    assert!(
        large < small / 3.0,
        "larger batches should track more closely: {large:e} vs {small:e}"
    );
}

/// The estimators of issue 15 on the paper's experiment (one seed; the note reports three):
/// `model-based` with the moving average at the paper's budget, and `baseline` at 30 times
/// the budget (scaled-down run), end within 2.5 times the exact mode's final norm, where the
/// paper's estimator stays above 10 times.
#[test]
fn model_based_and_baseline_estimators_approach_the_exact_run() {
    use rrl::solve::algorithm1::Estimator;
    let final_norm = |p: &PaperAppendixA| {
        solve(
            &p.problem,
            &p.set,
            p.settings.clone(),
            p.theta0.clone(),
            p.xi0.clone(),
        )
        .0
        .grad_map_total()
    };
    let exact = final_norm(&PaperAppendixA::new().exact());
    let mut mb = PaperAppendixA::new();
    mb.settings.estimator = Estimator::ModelBased;
    mb.settings.ema = 0.2;
    let model_based = final_norm(&mb);
    assert!(
        model_based <= 2.5 * exact,
        "model-based + EMA: {model_based:.4e} against exact {exact:.4e}"
    );

    let exact_quick = final_norm(&PaperAppendixA::new().quick().exact());
    let mut bl = PaperAppendixA::new().quick().with_budget(30.0);
    assert_eq!(bl.settings.groups[0].m_lambda, 450);
    assert_eq!(bl.settings.groups[3].m_grad, 300);
    bl.settings.estimator = Estimator::Baseline;
    let baseline = final_norm(&bl);
    assert!(
        baseline <= 2.5 * exact_quick,
        "baseline at 30x: {baseline:.4e} against exact {exact_quick:.4e}"
    );
    let score = final_norm(&PaperAppendixA::new().quick());
    assert!(
        score >= 10.0 * exact_quick,
        "the paper's estimator at 1x: {score:.4e} against exact {exact_quick:.4e}"
    );
}

/// Everything a solve's log and result hold, as bits, from a run on `threads` threads.
type RunBits = (Vec<(u32, usize, u64, Vec<u64>)>, Vec<u64>, Vec<u64>, u64);

fn run_on_threads(built: &rrl::problem::Built, threads: usize) -> RunBits {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        let mut h = History::default();
        let r = rrl::problem::solve(built, &mut [&mut h], Limits::default()).unwrap();
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let log: Vec<_> =
            h.0.iter()
                .map(|a| {
                    let m = [a.objective, a.grad_map_theta, a.grad_map_xi];
                    (a.phase, a.iteration, a.samples, bits(&m))
                })
                .collect();
        (log, bits(&r.policy), bits(r.kernel.values()), r.samples)
    })
}

/// Small models run each step's projection, alias tables and two batches in halves on a
/// helper thread when there are two threads: the log and the result are the same bits as on
/// one thread, for every set the helper splits (L1 and L∞ boxes, L2 and KL balls, no set),
/// both estimators' paths and a random horizon.
#[test]
fn the_helper_thread_changes_no_bit() {
    // 60 x 4 x 6 = 1440 entries: projections and alias tables both in halves; 20 x 3 x 4 =
    // 240: projections only (the final robust evaluation is slow on the other sets).
    let cases = [
        ("s-rect-l1", "nominal", "score", "truncated", 60, 4, 6),
        ("sa-rect-l1", "nominal", "baseline", "random", 60, 4, 6),
        ("none", "nominal", "score", "truncated", 60, 4, 6),
        ("s-rect-linf", "nominal", "score", "truncated", 20, 3, 4),
        ("s-rect-l2", "full", "model-based", "truncated", 20, 3, 4),
        ("sa-rect-kl", "nominal", "score", "random", 20, 3, 4),
    ];
    for (set, support, estimator, horizon, states, actions, branching) in cases {
        let text = format!(
            r#"
[mdp]
source = "garnet"
states = {states}
actions = {actions}
branching = {branching}
seed = 5
gamma = 0.95

[ambiguity]
set = "{set}"
radius = {radius}
support = "{support}"

[utility]
kind = "state-entropy"

[solver]
algorithm = "algorithm1"
k = 3
t = 4
k2 = 3
t2 = 4
estimator = "{estimator}"
horizon = "{horizon}"
seed = 7
"#,
            radius = if set == "none" { 0.0 } else { 0.1 }
        );
        let built = rrl::io::problem::from_toml(&text, "helper.toml")
            .unwrap()
            .build()
            .unwrap();
        let go = |threads| run_on_threads(&built, threads);
        let (one, two) = (go(1), go(2));
        assert!(one.3 > 0, "{set}: sampled");
        assert_eq!(
            one, two,
            "{set} {estimator} {horizon}: 1 and 2 threads differ"
        );
    }
}

/// The helper thread's gradient batch pays the costs on transitions as the one-thread
/// estimator does: a CRAAM model whose rewards depend on the next state, with a state that
/// offers one action, under state entropy plus its linear cost, gives the same bits on 1 and
/// 2 threads for each estimator.
#[test]
fn the_helper_thread_pays_costs_on_transitions_as_one_thread_does() {
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("costs.csv");
    let mut rows = String::from("idstatefrom,idaction,idstateto,probability,reward\n");
    for s in 0..12 {
        let actions = if s == 11 { 1 } else { 2 };
        for a in 0..actions {
            for (j, p) in [0.5, 0.3, 0.2].iter().enumerate() {
                let to = (s + a + 3 * j + 1) % 12;
                let reward = ((s * 7 + a * 3 + to * 5) % 11) as f64 - 4.0;
                rows.push_str(&format!("{s},{a},{to},{p},{reward}\n"));
            }
        }
    }
    std::fs::write(&csv, rows).unwrap();
    for estimator in ["score", "baseline"] {
        let text = format!(
            r#"
[mdp]
source = "craam"
path = "{path}"
gamma = 0.9

[ambiguity]
set = "sa-rect-l1"
radius = 0.1
support = "nominal"

[utility]
kind = "sum"
occupancy = "normalized"
terms = [
  {{ kind = "state-entropy", weight = 1.0 }},
  {{ kind = "linear", weight = 0.1 }},
]

[solver]
algorithm = "algorithm1"
k = 3
t = 4
k2 = 3
t2 = 4
estimator = "{estimator}"
seed = 11
"#,
            path = csv.display()
        );
        let built = rrl::io::problem::from_toml(&text, "costs.toml")
            .unwrap()
            .build()
            .unwrap();
        assert!(
            built.utility.transition_cost().is_some(),
            "the model's costs sit on its transitions"
        );
        let (one, two) = (run_on_threads(&built, 1), run_on_threads(&built, 2));
        assert!(one.3 > 0, "sampled");
        assert_eq!(one, two, "{estimator}: 1 and 2 threads differ");
    }
}
