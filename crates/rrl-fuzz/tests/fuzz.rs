//! Issue 16: no input crashes rrl's readers. A short fuzz run of every target (part of the
//! test command; `cargo run -p rrl-fuzz` runs long ones), and every input that once crashed
//! (`regressions/<target>/`) run again.

use std::time::Duration;

use rrl_fuzz::{fuzz, run_one, TARGETS};

/// Inputs per target in the short run (with a time cap for a loaded machine).
const SHORT_RUNS: u64 = 100_000;

#[test]
fn short_fuzz_runs_find_no_crash() {
    for target in TARGETS {
        let r = fuzz(target, 2026, SHORT_RUNS, Duration::from_secs(45));
        eprintln!("{}: {} inputs in {:.1} s", target.name(), r.runs, r.seconds);
        assert!(
            r.crashes.is_empty(),
            "{}: {} crashes, the first: {} on {:?}",
            target.name(),
            r.crashes.len(),
            r.crashes[0].message,
            String::from_utf8_lossy(&r.crashes[0].input)
        );
        assert!(r.runs > 0);
    }
}

#[test]
fn every_regression_input_runs_without_a_crash() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("regressions");
    let mut n = 0;
    for target in TARGETS {
        let dir = root.join(target.name());
        let Ok(entries) = std::fs::read_dir(&dir) else {
            continue;
        };
        for e in entries {
            let path = e.unwrap().path();
            let input = std::fs::read(&path).unwrap();
            if let Some(m) = run_one(target, &input) {
                panic!("{}: {}", path.display(), m);
            }
            n += 1;
        }
    }
    assert!(n >= 15, "only {n} regression inputs");
}
