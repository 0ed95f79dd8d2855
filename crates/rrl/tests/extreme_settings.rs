//! Issue 16: extreme but valid settings give finite answers. Every set × every algorithm ×
//! every utility on small models with the edge cases (one state, a state with one action,
//! an unreachable state), at γ = 0 and γ = 0.999, radius 0 and the largest meaningful
//! radius, floors at their limit: each run either returns a report whose numbers are all
//! finite, or refuses the combination as bad input with a message (a method that does not
//! apply) — never a panic, never a NaN.

use std::path::Path;

use rrl::problem::{solve, RunError};

fn write_models(dir: &Path) -> Vec<(&'static str, std::path::PathBuf, usize)> {
    let models = [
        (
            "one-state",
            r#"{"initial": [1.0], "transitions": [[[1.0], [1.0]]], "cost": [[1.0, 0.5]]}"#,
            1,
        ),
        (
            "single-action",
            r#"{"initial": [0.5, 0.25, 0.25],
                "transitions": [[[0.5, 0.5, 0.0], [0.0, 0.5, 0.5]], [[0.2, 0.3, 0.5], [1.0, 0.0, 0.0]], [[0.0, 0.0, 1.0], [0.0, 0.0, 0.0]]],
                "cost": [[1.0, 2.0], [0.0, 3.0], [0.5, 0.0]],
                "available": [[true, true], [true, true], [true, false]]}"#,
            3,
        ),
        (
            "unreachable",
            r#"{"initial": [1.0, 0.0, 0.0],
                "transitions": [[[0.9, 0.1, 0.0], [0.1, 0.9, 0.0]], [[0.5, 0.5, 0.0], [0.0, 1.0, 0.0]], [[0.0, 0.0, 1.0], [0.3, 0.3, 0.4]]],
                "cost": [[1.0, 0.2], [0.0, 1.0], [2.0, 2.0]]}"#,
            3,
        ),
        (
            "two-state",
            include_str!("../../../examples/data/two-state.json"),
            2,
        ),
    ];
    models
        .iter()
        .map(|(name, text, n)| {
            let p = dir.join(format!("{name}.json"));
            std::fs::write(&p, text).unwrap();
            (*name, p, *n)
        })
        .collect()
}

/// A uniform policy over the offered actions (the single-action model's last state offers
/// action 0 only).
fn uniform_table(model: &str, n: usize) -> String {
    let mut rows = vec!["[0.5, 0.5]"; n];
    if model == "single-action" {
        rows[n - 1] = "[1.0, 0.0]";
    }
    format!("[{}]", rows.join(", "))
}

fn indicator_table(n: usize) -> String {
    format!("[{}]", vec!["[0.0, 1.0]"; n].join(", "))
}

/// A refusal names the key and says why (`RRL_GRID_REFUSALS=1` lists them).
fn refusal(case: &str, e: &rrl::problem::ProblemError) {
    assert!(e.field.starts_with('['), "{case}: {e}");
    assert!(!e.message.is_empty(), "{case}");
    if std::env::var_os("RRL_GRID_REFUSALS").is_some() {
        let m: String = e.message.chars().take(90).collect();
        eprintln!("REFUSED {}: {m}", e.field);
    }
}

#[test]
fn extreme_settings_give_finite_answers_or_a_located_refusal() {
    let dir = tempfile::tempdir().unwrap();
    let models = write_models(dir.path());
    let clock = std::time::Instant::now();
    let (mut ran, mut refused) = (0, 0);
    for (model, path, n) in &models {
        let n = *n;
        let sets = [
            ("none", 0.0, 0.0, "full"),
            ("sa-rect-l1", 0.0, 0.0, "full"),
            ("sa-rect-l1", 2.0, 0.0, "full"),
            ("sa-rect-l1", 0.5, 1.0 / n as f64, "full"),
            ("s-rect-l1", 2.0, 0.0, "full"),
            ("sa-rect-linf", 1.0, 0.0, "full"),
            ("s-rect-linf", 1.0, 0.0, "nominal"),
            ("sa-rect-l2", 2.0, 0.0, "full"),
            ("s-rect-l2", 0.5, 0.0, "full"),
            ("sa-rect-kl", 0.5, 0.0, "nominal"),
        ];
        let utilities = [
            "kind = \"linear\"".to_string(),
            "kind = \"state-entropy\"".to_string(),
            "kind = \"state-action-entropy\"\noccupancy = \"normalized\"".to_string(),
            format!("kind = \"kl-imitation\"\nexpert_policy = {}", uniform_table(model, n)),
            format!("kind = \"distance\"\nexpert_policy = {}", uniform_table(model, n)),
            format!(
                "kind = \"constrained\"\noccupancy = \"normalized\"\nconstraints = [{{ cost = {}, threshold = 0.9 }}]",
                indicator_table(n)
            ),
            "kind = \"entropy-regularized\"\nmu = 0.1".to_string(),
        ];
        let algorithms = [
            "algorithm = \"ppi\"",
            "algorithm = \"robust-vi\"",
            "algorithm = \"robust-vi-gs\"",
            "algorithm = \"robust-mpi\"",
            "algorithm = \"algorithm1\"\nmode = \"exact\"\nk = 3\nt = 2\nk2 = 3\nt2 = 2",
            "algorithm = \"algorithm1\"\nestimator = \"model-based\"\nk = 2\nt = 2\nk2 = 2\nt2 = 2\ngroups = [{ m_lambda = 4, h_lambda = 20, m_grad = 4, h_grad = 20 }, { m_lambda = 4, h_lambda = 20, m_grad = 4, h_grad = 20 }, { m_lambda = 4, h_lambda = 20, m_grad = 4, h_grad = 20 }, { m_lambda = 4, h_lambda = 20, m_grad = 4, h_grad = 20 }]",
            "algorithm = \"algorithm2\"\nk = 10",
            "algorithm = \"double-loop\"\nk = 10",
        ];
        for gamma in [0.0, 0.999] {
            for (set, radius, floor, support) in sets {
                for utility in &utilities {
                    for algorithm in algorithms {
                        let text = format!(
                            "[mdp]\nsource = \"json\"\npath = {path:?}\ngamma = {gamma:?}\n\
                             [ambiguity]\nset = \"{set}\"\nradius = {radius:?}\nfloor = {floor:?}\nsupport = \"{support}\"\n\
                             [utility]\n{utility}\n[solver]\n{algorithm}\n"
                        );
                        let case = format!("{model}, γ = {gamma}, {set} {radius} floor {floor}, {utility}, {algorithm}");
                        let built = match rrl::io::problem::from_toml(&text, "grid.toml")
                            .and_then(|s| s.build())
                        {
                            Ok(b) => b,
                            Err(e) => {
                                refusal(&case, &e);
                                refused += 1;
                                continue;
                            }
                        };
                        match solve(&built, &mut [], Default::default()) {
                            Ok(r) => {
                                ran += 1;
                                let finite = |what: &str, xs: &[f64]| {
                                    if let Some(x) = xs.iter().find(|x| !x.is_finite()) {
                                        panic!(
                                            "{case}: {what} has {x} (status {:?}: {})",
                                            r.status, r.message
                                        );
                                    }
                                };
                                finite("objective", &[r.objective, r.worst_case]);
                                finite("policy", &r.policy);
                                finite("occupancy", &r.occupancy);
                                finite("kernel", r.kernel.values());
                                if let Some(v) = &r.values {
                                    finite("values", v);
                                }
                            }
                            Err(RunError::Problem(e)) => {
                                refusal(&case, &e);
                                refused += 1;
                            }
                            Err(e) => panic!("{case}: {e}"),
                        }
                    }
                }
            }
        }
    }
    eprintln!(
        "{ran} runs, {refused} refusals in {:.1} s",
        clock.elapsed().as_secs_f64()
    );
    assert!(ran >= 1000, "{ran} runs, {refused} refusals");
}
