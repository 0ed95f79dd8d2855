//! The typed problem API: problem files round-trip through the spec, specs built in code run
//! like files, and errors name the key path, line and column.

use std::path::PathBuf;

use rrl::ambiguity::{build, Radius, Support};
use rrl::io::problem::{from_toml, load, to_toml};
use rrl::model::generators::garnet;
use rrl::problem::{
    AlgorithmName, Parameterization, ProblemSpec, SetKind, Source, Status, UtilityKind,
};
use rrl::robust::{Nature, RobustMdp};
use rrl::solve::robust_dp::{self, DpSettings};

fn examples() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../examples")
}

/// TOML → spec → TOML → spec is the identity for every example, and the TOML it writes is a
/// fixed point.
#[test]
fn every_example_round_trips() {
    let mut n = 0;
    for entry in std::fs::read_dir(examples()).unwrap() {
        let path = entry.unwrap().path();
        // Problem files only (sweep files, `sweep-*.toml`, are Python's).
        let name = path.file_name().unwrap().to_string_lossy().to_string();
        if path.extension().and_then(|e| e.to_str()) != Some("toml") || name.starts_with("sweep-") {
            continue;
        }
        let mut spec = load(&path).unwrap_or_else(|e| panic!("{e}"));
        spec.file = None;
        let text = to_toml(&spec);
        let again = from_toml(&text, "round trip").unwrap_or_else(|e| panic!("{e}\n{text}"));
        assert_eq!(again, spec, "{}:\n{text}", path.display());
        assert_eq!(to_toml(&again), text, "{}", path.display());
        n += 1;
    }
    assert!(n >= 10, "only {n} examples");
}

/// A spec built in code solves to what robust DP on the same objects gives.
#[test]
fn a_spec_built_in_code_solves_like_the_library() {
    let spec = ProblemSpec::new(Source::Garnet {
        states: 30,
        actions: 3,
        branching: Some(5),
        seed: 4,
    })
    .with_gamma(0.9)
    .with_ambiguity(SetKind::SRectL1, 0.2)
    .with_algorithm(AlgorithmName::Ppi.default_settings());
    let built = spec.build().unwrap();
    let report = rrl::problem::solve(&built, &mut [], Default::default()).unwrap();
    assert_eq!(report.status, Status::Converged);
    assert_eq!(report.algorithm, "ppi");

    let mdp = garnet(30, 3, 5, 0.9, 4);
    let set = build(
        "s-rect-l1",
        mdp.kernel(),
        &Radius::Scalar(0.2),
        Support::Full,
        0.0,
    )
    .unwrap();
    let direct = robust_dp::solve(
        RobustMdp::new(&mdp, set.as_ref(), Nature::Adversarial),
        DpSettings::default(),
    )
    .unwrap();
    assert_eq!(report.objective, direct.objective);
    // Values are the returned policy's robust values, to the solve's tolerance.
    let v = report.values.as_deref().unwrap();
    let gap = v
        .iter()
        .zip(&direct.values)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(gap < 1e-6, "{gap}");
    // The worst case of the returned policy is its robust value, within the tolerance.
    assert!((report.worst_case - direct.objective).abs() < 1e-6);
}

/// Names come from the enums, and a spec's TOML reads back in a file.
#[test]
fn names_and_defaults() {
    assert_eq!(SetKind::SaRectLinf.name(), "sa-rect-linf");
    assert_eq!(AlgorithmName::RobustViGs.to_string(), "robust-vi-gs");
    assert_eq!(
        UtilityKind::StateActionEntropy {}.name(),
        "state-action-entropy"
    );
    let spec = ProblemSpec::new(Source::RiverSwim { states: 6 })
        .with_gamma(0.9)
        .with_policy(Parameterization::Softmax { bound: 5.0 });
    // No algorithm named: robust DP for the linear utility.
    assert_eq!(spec.algorithm().name(), AlgorithmName::Ppi);
    let text = to_toml(&spec);
    assert!(text.contains("source = \"river-swim\""), "{text}");
    assert!(text.contains("parameterization = \"softmax\""), "{text}");
    assert_eq!(from_toml(&text, "t").unwrap(), spec);
}

/// Errors carry the key path, the line and the column.
#[test]
fn errors_are_located() {
    let cases: &[(&str, &str, (usize, usize), &str)] = &[
        (
            "[mdp]\nsource = \"garnet\"\ngamma = 0.9\n[solver]\ntolerance = \"tight\"\n",
            "[solver] tolerance",
            (5, 13),
            "expected f64",
        ),
        (
            "[mdp]\nsource = \"garnet\"\ncapacity = 3\ngamma = 0.9\n",
            "[mdp] capacity",
            (3, 1),
            "for source \"garnet\"",
        ),
        (
            "[mdp]\nsource = \"garnet\"\ngamma = 0.9\n[utility]\nkind = \"sum\"\nterms = [{ kind = \"linear\" }, { kind = \"entropy-regularized\", mu = \"x\" }]\n",
            "[utility] terms[1].mu",
            (6, 68),
            "expected f64",
        ),
        (
            "[mdp]\nsource = \"garnet\"\ngamma = 0.9\n[solver]\nalgorithm = \"foo\"\n",
            "[solver] algorithm",
            (5, 13),
            "`double-loop`",
        ),
        (
            "[mdp]\nsource = \"garnet\"\ngamma = 0.9\n[solver]\nalgorithm = \"algorithm2\"\nk2 = 3\n",
            "[solver] k2",
            (6, 1),
            "unknown field `k2`",
        ),
    ];
    for (text, field, at, words) in cases {
        let e = from_toml(text, "p.toml").unwrap_err();
        assert_eq!(&e.field, field, "{e}");
        assert_eq!(e.location, Some(*at), "{e}");
        assert!(e.message.contains(words), "{e}");
        assert!(e.to_string().starts_with("p.toml:"), "{e}");
    }
}

/// Bad values a spec can hold are refused when built, naming the key.
#[test]
fn build_refuses_bad_values() {
    let base = || ProblemSpec::new(Source::GridWorld {});
    let e = base()
        .with_policy(Parameterization::LogLinear {
            features: vec![vec![vec![1.0]; 4]; 25],
            bound: -1.0,
        })
        .build()
        .err()
        .unwrap();
    assert_eq!(e.field, "[policy] bound");
    let e = ProblemSpec::new(Source::Garnet {
        states: 5,
        actions: 2,
        branching: None,
        seed: 0,
    })
    .build()
    .err()
    .unwrap();
    assert_eq!(e.field, "[mdp] gamma");
    assert_eq!(e.file, "problem");
}

/// `support = "full"` is noted where it makes nature's kernel at least 10^7 entries and ten
/// times the model's: a sparse 10,000-state Garnet (4 × 10,000² = 4·10^8 against 4·10^5), not a
/// small or dense model, not `support = "nominal"` or set `none`, and not a size that building
/// refuses anyway.
#[test]
fn full_support_on_a_large_sparse_model_is_noted() {
    let spec = |states: usize, branching: usize, extra: &str| {
        let text = format!(
            "[mdp]\nsource = \"garnet\"\nstates = {states}\nactions = 4\nbranching = {branching}\n\
             seed = 1\ngamma = 0.9\n[ambiguity]\nset = \"s-rect-l1\"\nradius = 0.1\n{extra}"
        );
        from_toml(&text, "t.toml").unwrap()
    };
    let noted = |s: &rrl::problem::ProblemSpec| s.note_for(&s.build_model().unwrap());
    let note = noted(&spec(10_000, 10, "")).expect("noted");
    assert!(
        note.contains("S·A·S = 400,000,000 entries, 1000× the model's 400,000"),
        "{note}"
    );
    assert!(note.contains("support = \"nominal\""), "{note}");
    assert_eq!(noted(&spec(10_000, 10, "support = \"nominal\"\n")), None);
    // 1,000 states: 4·10^6 entries, under the threshold.
    assert_eq!(noted(&spec(1_000, 10, "")), None);
    // 1,600 states with every next state listed: the model is as large as nature's kernel.
    assert_eq!(noted(&spec(1_600, 1_600, "")), None);
    let mut none = spec(10_000, 10, "");
    none.ambiguity.set = rrl::problem::SetKind::None;
    assert_eq!(noted(&none), None);
    // 200,000 states: 1.6·10^11 entries, which building refuses with its own error.
    assert_eq!(noted(&spec(200_000, 10, "")), None);
}
