//! `rrl-fuzz`: long fuzz runs of rrl's readers (issue 16). Crashing inputs are written to
//! `--crashes` (default `target/fuzz-crashes`), one file per crash, to become regression
//! tests in `crates/rrl-fuzz/regressions/<target>/`.
//!
//!     cargo run -p rrl-fuzz -- [--target NAME|all] [--runs N] [--seconds S] [--seed N]

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use rrl_fuzz::{fuzz, Target, TARGETS};

fn main() -> ExitCode {
    let mut targets: Vec<Target> = TARGETS.to_vec();
    let mut runs = 10_000_000u64;
    let mut seconds = f64::INFINITY;
    let mut seed = 0u64;
    let mut crashes = PathBuf::from("target/fuzz-crashes");
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = || args.next().unwrap_or_default();
        match a.as_str() {
            "--target" => {
                let v = value();
                if v != "all" {
                    match Target::from_name(&v) {
                        Some(t) => targets = vec![t],
                        None => {
                            let names: Vec<&str> = TARGETS.iter().map(|t| t.name()).collect();
                            eprintln!("error: --target {v:?}: one of {names:?} or \"all\"");
                            return ExitCode::from(2);
                        }
                    }
                }
            }
            "--runs" | "--seconds" | "--seed" => {
                let v = value();
                let ok = match a.as_str() {
                    "--runs" => v.parse().map(|x| runs = x).is_ok(),
                    "--seed" => v.parse().map(|x| seed = x).is_ok(),
                    _ => v
                        .parse::<f64>()
                        .ok()
                        .filter(|x| *x > 0.0)
                        .map(|x| seconds = x)
                        .is_some(),
                };
                if !ok {
                    eprintln!("error: {a} {v:?}: expected a positive number");
                    return ExitCode::from(2);
                }
            }
            "--crashes" => crashes = PathBuf::from(value()),
            "-h" | "--help" => {
                println!(
                    "rrl-fuzz [--target craam|npy|json-model|problem|policy|all] [--runs N (10^7)] \
                     [--seconds S] [--seed N] [--crashes DIR]"
                );
                return ExitCode::SUCCESS;
            }
            other => {
                eprintln!("error: unknown argument {other:?} (see --help)");
                return ExitCode::from(2);
            }
        }
    }
    let mut found = 0;
    for t in targets {
        let time = Duration::try_from_secs_f64(seconds).unwrap_or(Duration::MAX);
        let r = fuzz(t, seed, runs, time);
        println!(
            "{:<11} {:>10} inputs in {:>8.1} s ({:>8.0}/s): {} crashes",
            t.name(),
            r.runs,
            r.seconds,
            r.runs as f64 / r.seconds.max(1e-9),
            r.crashes.len()
        );
        for (i, c) in r.crashes.iter().enumerate() {
            let _ = std::fs::create_dir_all(&crashes);
            let path = crashes.join(format!("{}-{seed}-{i}", t.name()));
            let _ = std::fs::write(&path, &c.input);
            println!("  {}: {}", path.display(), c.message);
        }
        found += r.crashes.len();
    }
    if found > 0 {
        ExitCode::from(1)
    } else {
        ExitCode::SUCCESS
    }
}
