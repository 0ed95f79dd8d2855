use std::sync::Arc;
use std::time::Instant;

use rrl::eval::{EvalSettings, Problem};
use rrl::kernel::DirectKernel;
use rrl::model::generators::garnet;
use rrl::policy::{Direct, PolicyParameterization};
use rrl::utility::{Shape, StateEntropy};

fn main() {
    let n: usize = std::env::args()
        .nth(1)
        .map(|s| s.parse().unwrap())
        .unwrap_or(1000);
    let b: usize = std::env::args()
        .nth(2)
        .map(|s| s.parse().unwrap())
        .unwrap_or(n);
    let na: usize = std::env::args()
        .nth(3)
        .map(|s| s.parse().unwrap())
        .unwrap_or(10);
    let t = Instant::now();
    let mdp = garnet(n, na, b, 0.95, 1);
    eprintln!("build {:?}", t.elapsed());
    let shape = Shape::new(n, na);
    let pol = Arc::new(Direct::new(shape, 0.0));
    let theta = pol.uniform();
    let prob = Problem::new(
        &mdp,
        Arc::new(StateEntropy),
        pol,
        Arc::new(DirectKernel::new(mdp.kernel().pattern().clone())),
        EvalSettings::default(),
    );
    let mut ws = prob.workspace();
    let xi = mdp.kernel().values().to_vec();
    let (mut gt, mut gx) = (vec![0.0; theta.len()], vec![0.0; xi.len()]);
    for _ in 0..5 {
        let t = Instant::now();
        prob.evaluate(&mut ws, &theta, &xi).unwrap();
        let t1 = t.elapsed();
        let t = Instant::now();
        prob.gradients_into(&mut ws, &theta, &xi, &mut gt, &mut gx)
            .unwrap();
        eprintln!("evaluate {:?}  evaluate+gradients {:?}", t1, t.elapsed());
    }
}
