//! Full exact evaluation (λ, V^r, both gradients): a dense 1,000 × 10 kernel and a sparse
//! 100,000 × 4 kernel with 10 next states per row (issue: core).

use std::sync::Arc;

use rrl::eval::{EvalSettings, Problem, ProblemWorkspace};
use rrl::kernel::DirectKernel;
use rrl::model::{generators::garnet, Mdp};
use rrl::policy::{Direct, PolicyParameterization};
use rrl::utility::{Shape, StateEntropy};

fn main() {
    divan::main();
}

struct Case {
    prob: Problem,
    ws: ProblemWorkspace,
    theta: Vec<f64>,
    xi: Vec<f64>,
    gt: Vec<f64>,
    gx: Vec<f64>,
}

fn case(mdp: Mdp) -> Case {
    let shape = Shape::new(mdp.n_states(), mdp.n_actions());
    let pol = Arc::new(Direct::new(shape, 0.0));
    let theta = pol.uniform();
    let prob = Problem::new(
        &mdp,
        Arc::new(StateEntropy),
        pol,
        Arc::new(DirectKernel::new(mdp.kernel().pattern().clone())),
        EvalSettings::default(),
    );
    let ws = prob.workspace();
    let xi = mdp.kernel().values().to_vec();
    Case {
        gt: vec![0.0; theta.len()],
        gx: vec![0.0; xi.len()],
        prob,
        ws,
        theta,
        xi,
    }
}

fn run(c: &mut Case) -> f64 {
    c.prob
        .gradients_into(&mut c.ws, &c.theta, &c.xi, &mut c.gt, &mut c.gx)
        .unwrap()
}

#[divan::bench(sample_count = 30)]
fn dense_1000x10(b: divan::Bencher) {
    let mut c = case(garnet(1000, 10, 1000, 0.95, 1));
    b.bench_local(|| run(&mut c));
}

#[divan::bench(sample_count = 10)]
fn sparse_100000x4_b10(b: divan::Bencher) {
    let mut c = case(garnet(100_000, 4, 10, 0.95, 2));
    run(&mut c);
    eprintln!("sparse solve: {:?}", c.ws.evaluator.last().report);
    b.bench_local(|| run(&mut c));
}
