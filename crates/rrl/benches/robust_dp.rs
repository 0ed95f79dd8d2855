//! Robust dynamic programming on the shared instances (`gen_garnet.py`, copied from
//! `../shared/bench/`): γ = 0.99, support `nominal`, tolerance 1e-6, one thread, CSV parsing
//! excluded (as in CRAAM2's figures). Each case prints its iterations, residual and guarantee
//! once before timing. `read_dense_csv` times the reading itself: the dense file's 1,000,000
//! lines into a model.

use std::path::PathBuf;
use std::sync::OnceLock;

use rrl::ambiguity::{build, Radius, Support};
use rrl::model::craam;
use rrl::model::Mdp;
use rrl::robust::{Nature, RobustMdp};
use rrl::solve::robust_dp::{solve, DpMethod, DpResult, DpSettings};

fn main() {
    divan::main();
}

/// The path of a shared instance, written by `gen_garnet.py` on first use.
fn instance_path(name: &str, args: [&str; 4]) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../target/bench-instances");
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(format!("{name}.csv"));
    if !path.exists() {
        let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("benches/gen_garnet.py");
        let status = std::process::Command::new("python3")
            .arg(script)
            .args(args)
            .arg(&path)
            .status()
            .expect("python3 runs gen_garnet.py");
        assert!(status.success());
    }
    path
}

fn instance(name: &str, args: [&str; 4]) -> Mdp {
    craam::parse(&read(name, args), 0.99).unwrap()
}

fn read(name: &str, args: [&str; 4]) -> String {
    std::fs::read_to_string(instance_path(name, args)).unwrap()
}

/// Reading the dense instance's file (1,000,000 lines) into a model, as `rrl` reads a CRAAM
/// path, on the threads rayon is given (`RAYON_NUM_THREADS`).
#[divan::bench(sample_count = 5, sample_size = 1)]
fn read_dense_csv(bencher: divan::Bencher) {
    let path = instance_path("dense", ["100", "100", "100", "1"]);
    bencher.bench(|| craam::read(std::fs::File::open(&path).unwrap(), 0.99).unwrap());
}

fn dense() -> &'static Mdp {
    static M: OnceLock<Mdp> = OnceLock::new();
    M.get_or_init(|| instance("dense", ["100", "100", "100", "1"]))
}

fn sparse() -> &'static Mdp {
    static M: OnceLock<Mdp> = OnceLock::new();
    M.get_or_init(|| instance("sparse", ["1000", "10", "10", "2"]))
}

/// One solve of the benchmark settings.
fn case(mdp: &Mdp, set: &str, method: DpMethod) -> DpResult {
    let set = build(
        set,
        mdp.kernel(),
        &Radius::Scalar(0.1),
        Support::Nominal,
        0.0,
    )
    .unwrap();
    let settings = DpSettings {
        method,
        tolerance: 1e-6,
        ..DpSettings::default()
    };
    solve(
        RobustMdp::new(mdp, set.as_ref(), Nature::Adversarial),
        settings,
    )
    .unwrap()
}

fn report(label: &str, mdp: &Mdp, set: &str, method: DpMethod) {
    let r = case(mdp, set, method);
    eprintln!(
        "{label} {set} {}: {:?}, {} iterations, {} sweeps, {} linear solves, residual {:.2e}, bound {:.2e}, {:.3} s, ρᵀv = {:.9}",
        method.name(),
        r.status,
        r.iterations,
        r.sweeps,
        r.linear_solves,
        r.residual,
        r.error_bound,
        r.seconds,
        r.objective
    );
}

const METHODS: [DpMethod; 4] = [
    DpMethod::PartialPolicyIteration,
    DpMethod::ModifiedPolicyIteration,
    DpMethod::ValueIteration,
    DpMethod::GaussSeidel,
];

/// Times one case; the first call of each bench prints every method's report first.
fn timed(once: &std::sync::Once, label: &str, mdp: &Mdp, set: &str, m: DpMethod) {
    once.call_once(|| {
        for m in METHODS {
            report(label, mdp, set, m)
        }
    });
    divan::black_box(case(mdp, set, m).values);
}

#[divan::bench(args = METHODS, sample_count = 3, sample_size = 1)]
fn dense_s_rect_l1(m: DpMethod) {
    static ONCE: std::sync::Once = std::sync::Once::new();
    timed(&ONCE, "dense 100x100", dense(), "s-rect-l1", m);
}

#[divan::bench(args = METHODS, sample_count = 3, sample_size = 1)]
fn dense_sa_rect_l1(m: DpMethod) {
    static ONCE: std::sync::Once = std::sync::Once::new();
    timed(&ONCE, "dense 100x100", dense(), "sa-rect-l1", m);
}

#[divan::bench(args = METHODS, sample_count = 3, sample_size = 1)]
fn sparse_s_rect_l1(m: DpMethod) {
    static ONCE: std::sync::Once = std::sync::Once::new();
    timed(&ONCE, "sparse 1000x10x10", sparse(), "s-rect-l1", m);
}

#[divan::bench(args = METHODS, sample_count = 3, sample_size = 1)]
fn sparse_sa_rect_l1(m: DpMethod) {
    static ONCE: std::sync::Once = std::sync::Once::new();
    timed(&ONCE, "sparse 1000x10x10", sparse(), "sa-rect-l1", m);
}
