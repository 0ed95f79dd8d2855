//! Sampling throughput on the paper's preset, and the full preset end to end (issue: Algorithm 1).

use rrl::ambiguity::AmbiguitySet;
use rrl::preset::PaperAppendixA;
use rrl::sample::{self, Batch, EstimatorSettings, HorizonMode, Sampler};
use rrl::solve::algorithm1::Algorithm1;
use rrl::solve::{run, Limits};

fn main() {
    divan::main();
}

const TRAJ: usize = 10_000;
const H: usize = 100;

/// Occupancy estimate from 10,000 trajectories of 100 steps (1M transitions), on one thread.
#[divan::bench(sample_count = 20)]
fn preset_sampling_one_thread(b: divan::Bencher) {
    let p = PaperAppendixA::new();
    let pi = p.problem.policy_of(&p.theta0);
    let k = p.set.nominal();
    let mut sampler = Sampler::new(k.pattern(), k.values(), &pi, &p.problem.initial);
    let est = EstimatorSettings {
        gamma: 0.95,
        horizon_mode: HorizonMode::Truncated,
        scale: 1.0,
        floor: 0.0,
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let mut call = 0;
    b.counter(divan::counter::ItemsCount::new(TRAJ * H))
        .bench_local(|| {
            call += 1;
            pool.install(|| {
                sample::occupancy_estimate(
                    &mut sampler,
                    1,
                    call,
                    Batch {
                        trajectories: TRAJ,
                        horizon: H,
                    },
                    &est,
                    p.problem.shape(),
                )
            })
        });
}

fn run_preset(p: &PaperAppendixA) -> f64 {
    let alg = Algorithm1::new(
        &p.problem,
        &p.set,
        p.settings.clone(),
        p.theta0.clone(),
        p.xi0.clone(),
    )
    .unwrap();
    run(alg, &mut [], Limits::default()).unwrap().objective
}

/// The full preset (31.2M sampled transitions plus exact metrics every outer iteration).
#[divan::bench(sample_count = 5)]
fn preset_full_sampled(b: divan::Bencher) {
    let p = PaperAppendixA::new();
    b.bench_local(|| run_preset(&p));
}

/// The full preset in exact mode.
#[divan::bench(sample_count = 5)]
fn preset_full_exact(b: divan::Bencher) {
    let p = PaperAppendixA::new().exact();
    b.bench_local(|| run_preset(&p));
}
