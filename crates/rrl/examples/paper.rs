//! Runs the paper's Appendix-A preset and prints the first and last records.
use rrl::preset::PaperAppendixA;
use rrl::solve::algorithm1::Algorithm1;
use rrl::solve::{run, History, Limits};

fn main() {
    let exact = std::env::args().any(|a| a == "--exact");
    let mut p = PaperAppendixA::new();
    if exact {
        p = p.exact();
    }
    let alg = Algorithm1::new(
        &p.problem,
        &p.set,
        p.settings.clone(),
        p.theta0.clone(),
        p.xi0.clone(),
    )
    .unwrap();
    let mut h = History::default();
    let res = run(alg, &mut [&mut h], Limits::default()).unwrap();
    for r in [&h.0[0], &h.0[1], &h.0[200], &h.0[h.0.len() - 1]] {
        println!(
            "{r:?} total {}",
            (r.grad_map_theta.powi(2) + r.grad_map_xi.powi(2)).sqrt()
        );
    }
    println!(
        "samples {} seconds {:.3} status {:?}",
        res.samples, res.seconds, res.status
    );
}
