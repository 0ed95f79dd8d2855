//! A 100,000-state Garnet (4 actions, 10 next states) solves, evaluates and certifies from the
//! command line within 2 GiB of memory per process, and within 3 times the model's own size
//! (issue: scale). Ignored in the quick suite (about three minutes); the README's test command
//! (`-- --include-ignored`) runs it.

#![cfg(unix)]

mod common;

use std::process::Command;

use common::{max_diff, read_json};

/// Runs the binary, returns (exit code, peak resident MiB of that process).
// The child is reaped by `wait4` (which also gives its peak memory), not `Child::wait`.
#[allow(clippy::zombie_processes)]
fn run(args: &[&str]) -> (i32, f64) {
    let child = Command::new(env!("CARGO_BIN_EXE_rrl"))
        .args(args)
        .spawn()
        .expect("starting rrl");
    let pid = child.id() as libc::pid_t;
    let mut status = 0;
    // SAFETY: plain-data out parameters for wait4.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    let r = unsafe { libc::wait4(pid, &mut status, 0, &mut usage) };
    assert_eq!(r, pid, "wait4: {}", std::io::Error::last_os_error());
    assert!(
        libc::WIFEXITED(status),
        "rrl {args:?} did not exit normally"
    );
    (libc::WEXITSTATUS(status), usage.ru_maxrss as f64 / 1024.0)
}

/// The fields of a result file this test checks.
#[derive(serde::Deserialize)]
struct Head {
    status: String,
    #[serde(default)]
    values: Vec<f64>,
    kernel: KernelHead,
    #[serde(default)]
    worst_case: f64,
    #[serde(default)]
    lower_bound: Option<f64>,
}

#[derive(serde::Deserialize)]
struct KernelHead {
    format: String,
}

/// Writes the uniform policy over 4 actions for `states` states to `dir/uniform.json`.
fn uniform_policy(dir: &std::path::Path, states: usize) -> std::path::PathBuf {
    let path = dir.join("uniform.json");
    let row = "[0.25,0.25,0.25,0.25]";
    std::fs::write(
        &path,
        format!("{{\"policy\": [{}]}}", vec![row; states].join(",")),
    )
    .unwrap();
    path
}

fn head(p: &std::path::Path) -> Head {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

#[test]
#[ignore = "about three minutes: the README's test command runs it (--include-ignored)"]
fn garnet_100k_solves_evaluates_and_certifies_within_2_gib() {
    let dir = tempfile::tempdir().unwrap();
    let problem = dir.path().join("garnet.toml");
    std::fs::write(
        &problem,
        "[mdp]\nsource = \"garnet\"\nstates = 100000\nactions = 4\nbranching = 10\nseed = 1\n\
         gamma = 0.99\n\n[ambiguity]\nset = \"s-rect-l1\"\nradius = 0.1\nsupport = \"nominal\"\n\n\
         [solver]\nalgorithm = \"ppi\"\n",
    )
    .unwrap();
    let p = problem.to_str().unwrap();
    let (solved, evaluated, certified) = (
        dir.path().join("solve.json"),
        dir.path().join("evaluate.json"),
        dir.path().join("certify.json"),
    );
    let certified_solve = dir.path().join("solve-certify.json");
    // The bound, and its "small multiple" of the model (which takes about 52 MiB:
    // 4 million transitions at 12 bytes, 400,000 pairs at 16): every command within 3 times.
    let limit: f64 = 2048.0;
    let small = 3.0 * 52.0;
    let (code, peak) = run(&["--quiet", "solve", p, "--out", solved.to_str().unwrap()]);
    assert_eq!(code, 0, "solve");
    eprintln!("solve peaked at {peak:.0} MiB");
    assert!(peak < limit.min(small), "solve peaked at {peak:.0} MiB");
    // `--certify` too: the solve, then its certificate (a second robust evaluation, the
    // bounds). It peaks at about 152 MiB, just under 3 times the model; the guard leaves it
    // 10 MiB more.
    let (code, peak) = run(&[
        "--quiet",
        "solve",
        p,
        "--certify",
        "--out",
        certified_solve.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "solve --certify");
    eprintln!("solve --certify peaked at {peak:.0} MiB");
    assert!(
        peak < limit.min(small + 10.0),
        "solve --certify peaked at {peak:.0} MiB"
    );
    let sc = head(&certified_solve);
    let lower = sc.lower_bound.expect("a certificate");
    assert!(
        (sc.worst_case - lower).abs() <= 1e-5 * sc.worst_case.abs(),
        "certificate {lower} .. {}",
        sc.worst_case
    );
    // Only the fields checked are read: a child's peak resident set starts from this
    // process's (it is spawned from it), so the whole result (hundreds of MB as JSON values)
    // is never built here.
    let s = head(&solved);
    assert_eq!(s.status, "converged");
    assert_eq!(s.kernel.format, "sparse");
    // The certificate does not change the solve.
    assert_eq!(s.values, sc.values);
    let vs = s.values;

    let policy = solved.to_str().unwrap();
    let (code, peak) = run(&[
        "--quiet",
        "evaluate",
        p,
        "--policy",
        policy,
        "--out",
        evaluated.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "evaluate");
    eprintln!("evaluate peaked at {peak:.0} MiB");
    assert!(peak < limit.min(small), "evaluate peaked at {peak:.0} MiB");
    // The robust values of the returned policy are its own (PPI's guarantee is 1e-6).
    let ve = head(&evaluated).values;
    let worst = max_diff(&vs, &ve);
    assert!(worst <= 2e-6, "evaluate differs from solve by {worst}");

    // A convex utility too (state entropy, the uniform policy): successive linearization from
    // 4 starts, each step an oracle call (robust policy evaluation) and a linearization. It
    // peaks at about 143 MiB.
    let entropy = dir.path().join("entropy.toml");
    std::fs::write(
        &entropy,
        std::fs::read_to_string(&problem).unwrap().replace(
            "[solver]",
            "[utility]\nkind = \"state-entropy\"\noccupancy = \"normalized\"\n\n[solver]",
        ),
    )
    .unwrap();
    let entropy_out = dir.path().join("entropy.json");
    let uniform = uniform_policy(dir.path(), 100_000);
    let (code, peak) = run(&[
        "--quiet",
        "evaluate",
        entropy.to_str().unwrap(),
        "--policy",
        uniform.to_str().unwrap(),
        "--out",
        entropy_out.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "state-entropy evaluate");
    eprintln!("state-entropy evaluate peaked at {peak:.0} MiB");
    assert!(
        peak < limit.min(small),
        "state-entropy evaluate peaked at {peak:.0} MiB"
    );
    let e = head(&entropy_out);
    // Σ d log d of a state distribution lies in [−ln S, 0].
    assert!(
        e.status == "converged" && (-(100_000f64.ln())..=0.0).contains(&e.worst_case),
        "state entropy: {} {}",
        e.status,
        e.worst_case
    );

    let (code, peak) = run(&[
        "--quiet",
        "certify",
        p,
        "--policy",
        policy,
        "--out",
        certified.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "certify");
    eprintln!("certify peaked at {peak:.0} MiB");
    assert!(peak < limit.min(small), "certify peaked at {peak:.0} MiB");
    let c = read_json(&certified);
    let (upper, lower) = (
        c["worst_case"].as_f64().unwrap(),
        c["lower_bound"].as_f64().unwrap(),
    );
    // A robust-optimal policy of an s-rectangular set with a linear utility: the bound at its
    // saddle kernel closes the gap up to the solves' accuracy.
    assert!(
        lower <= upper + 1e-7 * upper.abs() && upper - lower <= 1e-5 * upper.abs(),
        "certificate {lower} .. {upper}"
    );
}

/// State entropy at 10,000 states certifies by its Lagrangian dual (the conic program's
/// factorization would fill in to a dense block): a valid bound below the worst case, within
/// 3 times the model's memory (about 5.2 MiB: 400,000 transitions, 40,000 pairs).
#[test]
#[ignore = "about 20 seconds: the README's test command runs it (--include-ignored)"]
fn garnet_10k_certifies_state_entropy_by_its_dual() {
    let dir = tempfile::tempdir().unwrap();
    let problem = dir.path().join("garnet.toml");
    std::fs::write(
        &problem,
        "[mdp]\nsource = \"garnet\"\nstates = 10000\nactions = 4\nbranching = 10\nseed = 7\n\
         gamma = 0.99\n\n[ambiguity]\nset = \"s-rect-l1\"\nradius = 0.1\nsupport = \"nominal\"\n\n\
         [utility]\nkind = \"state-entropy\"\n\n[solver]\nalgorithm = \"algorithm1\"\n",
    )
    .unwrap();
    let uniform = uniform_policy(dir.path(), 10_000);
    let out = dir.path().join("certify.json");
    let (code, peak) = run(&[
        "--quiet",
        "certify",
        problem.to_str().unwrap(),
        "--policy",
        uniform.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "certify");
    eprintln!("state-entropy certify at 10k peaked at {peak:.0} MiB");
    // The process's own floor (binary, threads, allocator) is about 9 MiB (a two-state
    // model's certify); it peaks at about 24 MiB.
    assert!(peak < 12.0 + 3.0 * 5.2, "peaked at {peak:.0} MiB");
    let c = read_json(&out);
    let (upper, lower) = (
        c["worst_case"].as_f64().unwrap(),
        c["lower_bound"].as_f64().unwrap(),
    );
    let message = c["message"].as_str().unwrap();
    // Σ d log d with mass 1/(1 − γ) = 100 over 10,000 states is at least 100 ln(100/10,000)
    // (Jensen) under every kernel, so every kernel's minimum is too: a bound far below that
    // would be useless. This one is within 0.002 of it (the kernels nearly reach the uniform
    // occupancy).
    let floor = 100.0 * (100.0f64 / 10_000.0).ln();
    assert!(
        c["status"] == "converged" && floor - 0.01 <= lower && lower <= upper,
        "{message}"
    );
    assert!(message.contains("lagrangian dual"), "{message}");
}
