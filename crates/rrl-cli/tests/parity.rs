//! The field's reference numbers through the binary (issue: parity): rewards on transitions,
//! partial action sets, general-utility solvers on the boundary, feasible starts and floors.
//! Every expected number is CRAAM's, a closed form or an independent computation named beside it.

use std::path::Path;

mod common;

use assert_cmd::Command;
use common::*;
use serde_json::Value;

fn rrl() -> Command {
    let mut c = Command::cargo_bin("rrl").unwrap();
    c.arg("--quiet");
    c
}

/// Writes `files` and `problem.toml` into `dir`, runs `rrl <command> problem.toml --out
/// out.json [extra]`, checks the exit code and returns the result.
fn run(dir: &Path, problem: &str, files: &[(&str, &str)], extra: &[&str], code: i32) -> Value {
    for (name, text) in files {
        std::fs::write(dir.join(name), text).unwrap();
    }
    std::fs::write(dir.join("problem.toml"), problem).unwrap();
    let out = dir.join("out.json");
    let _ = std::fs::remove_file(&out);
    let mut cmd = rrl();
    cmd.arg(extra[0])
        .arg(dir.join("problem.toml"))
        .arg("--out")
        .arg(&out);
    cmd.args(&extra[1..]);
    cmd.assert().code(code);
    serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap()
}

const COIN: &str = "idstatefrom,idaction,idstateto,probability,reward\n\
    0,0,0,0.5,1\n0,0,1,0.5,2\n1,0,0,0.5,1\n1,0,1,0.5,2\n";

#[test]
fn coin_flip_and_lottery_match_craam() {
    let d = tempfile::tempdir().unwrap();
    for (radius, robust, optimistic) in [(2.0, 10.0, 20.0), (0.5, 12.5, 17.5), (0.0, 15.0, 15.0)] {
        for (nature, expect) in [("adversarial", robust), ("optimistic", optimistic)] {
            let p = format!(
                "[mdp]\nsource = \"craam\"\npath = \"coin.csv\"\ngamma = 0.9\n\
                 [ambiguity]\nset = \"sa-rect-l1\"\nradius = {radius}\nsupport = \"nominal\"\n\
                 [solver]\nalgorithm = \"ppi\"\nnature = \"{nature}\"\ntolerance = 1e-10\n"
            );
            let extra: &[&str] = if nature == "adversarial" {
                &["solve", "--certify"]
            } else {
                &["solve"]
            };
            let r = run(d.path(), &p, &[("coin.csv", COIN)], extra, 0);
            if nature == "adversarial" {
                assert!(
                    r["gap"].as_f64().unwrap().abs() < 1e-6,
                    "t={radius}: gap {}",
                    r["gap"]
                );
            }
            for v in floats(&r["values"]) {
                assert!(
                    (v - expect).abs() < 1e-7,
                    "t={radius} {nature}: {v} vs {expect}"
                );
            }
        }
    }
    let lottery = "idstatefrom,idaction,idstateto,probability,reward\n\
        0,0,1,0.5,0\n0,0,2,0.5,0\n0,1,3,0.5,0\n0,1,4,0.5,0\n\
        1,0,1,1,2\n2,0,2,1,3\n3,0,3,1,1\n4,0,4,1,4\n";
    let p = "[mdp]\nsource = \"craam\"\npath = \"lottery.csv\"\ngamma = 0.9\n\
             [ambiguity]\nset = \"s-rect-l1\"\nradius = 1.0\nsupport = \"nominal\"\n\
             [solver]\nalgorithm = \"ppi\"\ntolerance = 1e-10\n";
    let r = run(
        d.path(),
        p,
        &[("lottery.csv", lottery)],
        &["solve", "--certify"],
        0,
    );
    assert!(
        (floats(&r["values"])[0] - 19.125).abs() < 1e-7,
        "{}",
        r["values"]
    );
    let pol: Vec<Vec<f64>> = r["policy"].as_array().unwrap().iter().map(floats).collect();
    assert!((pol[0][0] - 0.75).abs() < 1e-7 && (pol[0][1] - 0.25).abs() < 1e-7);
    for row in &pol[1..] {
        assert_eq!(row, &vec![1.0, 0.0], "states 1-4 offer one action");
    }
    assert!(r["gap"].as_f64().unwrap().abs() < 1e-6);
}

const CHAIN: &str = "idstatefrom,idaction,idstateto,probability,reward\n\
    0,1,1,1,0\n1,1,2,1,0\n2,1,2,1,1.1\n0,0,0,1,0\n1,0,0,1,1.0\n2,0,1,1,1.0\n";

fn regularized_chain(mu: f64, algorithm: &str) -> String {
    format!(
        "[mdp]\nsource = \"craam\"\npath = \"chain.csv\"\ngamma = 0.9\ninitial = 0\n\
         [ambiguity]\nset = \"s-rect-l1\"\nradius = 0.0\nsupport = \"nominal\"\n\
         [utility]\nkind = \"entropy-regularized\"\nmu = {mu}\n\
         [solver]\nalgorithm = \"{algorithm}\"\n"
    )
}

#[test]
fn entropy_regularized_chain_from_every_general_utility_solver() {
    // Soft value iteration V(s) = μ log Σ_a exp((r + γ V(s'))/μ) at μ = 1 (computed apart).
    let v_star = [12.085569, 13.034281, 14.063224];
    let pi_star = [0.701372, 0.685656, 0.736149];
    let d = tempfile::tempdir().unwrap();
    for alg in ["algorithm2", "double-loop"] {
        let r = run(
            d.path(),
            &regularized_chain(1.0, alg),
            &[("chain.csv", CHAIN)],
            &["solve"],
            0,
        );
        let v = floats(&r["values"]);
        for s in 0..3 {
            assert!(
                (v[s] - v_star[s]).abs() < 1e-5 * v_star[s],
                "{alg}: V = {v:?}"
            );
            let p1 = floats(&r["policy"][s])[1];
            assert!((p1 - pi_star[s]).abs() < 1e-5, "{alg}: π(1|{s}) = {p1}");
        }
        assert_eq!(r["objective_sense"], "reward");
    }
    // Sampled Algorithm 1 (paper defaults) finishes near the optimum.
    let r = run(
        d.path(),
        &regularized_chain(1.0, "algorithm1"),
        &[("chain.csv", CHAIN)],
        &["solve"],
        0,
    );
    let v = floats(&r["values"]);
    assert!(
        (v[0] - v_star[0]).abs() < 0.02 * v_star[0],
        "algorithm1: {v:?}"
    );
    // Optima near the boundary: Algorithm 2 certifies them; every solver finishes with a
    // written result and never reports bad input.
    for mu in [0.1, 0.01] {
        let r = run(
            d.path(),
            &regularized_chain(mu, "algorithm2"),
            &[("chain.csv", CHAIN)],
            &["solve", "--certify"],
            0,
        );
        let gap = r["gap"].as_f64().unwrap();
        assert!(gap.abs() < 1e-6, "μ = {mu}: gap {gap}");
        for alg in ["double-loop", "algorithm1"] {
            let p = d.path().join("problem.toml");
            std::fs::write(&p, regularized_chain(mu, alg)).unwrap();
            let out = d.path().join("o.json");
            let a = rrl().arg("solve").arg(&p).arg("--out").arg(&out).assert();
            let code = a.get_output().status.code().unwrap();
            assert!(code == 0 || code == 1, "{alg} μ = {mu}: exit {code}");
            assert!(out.exists(), "{alg} μ = {mu}: no result written");
        }
    }
}

const TWO_STATE: &str = r#"{"gamma": 0.9, "initial": [1.0, 0.0],
  "transitions": [[[0.9, 0.1], [0.1, 0.9]], [[0.1, 0.9], [0.9, 0.1]]],
  "cost": [[1.0, 1.2], [0.0, 0.2]]}"#;

fn constrained(algorithm: &str, threshold: f64) -> String {
    format!(
        "[mdp]\nsource = \"json\"\npath = \"two.json\"\n\
         [ambiguity]\nset = \"sa-rect-l1\"\nradius = 0.2\nsupport = \"full\"\n\
         [utility]\nkind = \"constrained\"\noccupancy = \"normalized\"\nmu = 1e-6\n\
         constraints = [{{ cost = [[0.0, 1.0], [0.0, 1.0]], threshold = {threshold} }}]\n\
         [solver]\nalgorithm = \"{algorithm}\"\n"
    )
}

#[test]
fn constrained_problems_find_a_feasible_start_or_say_infeasible() {
    // The robust constrained optimum 0.762857 at π(a1|s) = (0.1346, 0) (barrier μ = 1e-6 adds
    // about 1e-5); the uniform start violates the constraint (its action-1 share is 0.5).
    let d = tempfile::tempdir().unwrap();
    let r = run(
        d.path(),
        &constrained("algorithm2", 0.1),
        &[("two.json", TWO_STATE)],
        &["solve", "--certify"],
        0,
    );
    let f = r["objective"].as_f64().unwrap();
    assert!((f - 0.762857).abs() < 1e-4, "algorithm2: {f}");
    assert!(r["gap"].as_f64().unwrap().abs() < 1e-4);
    assert!(
        (floats(&r["policy"][0])[1] - 0.1346).abs() < 1e-3,
        "{}",
        r["policy"]
    );
    assert!(r["message"]
        .as_str()
        .unwrap()
        .contains("strictly feasible start"));
    let p = d.path().join("problem.toml");
    std::fs::write(&p, constrained("double-loop", 0.1)).unwrap();
    let out = d.path().join("dl.json");
    let a = rrl().arg("solve").arg(&p).arg("--out").arg(&out).assert();
    assert!(matches!(a.get_output().status.code(), Some(0 | 1)));
    let r: Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let f = r["objective"].as_f64().unwrap();
    assert!((f - 0.762857).abs() < 1e-4, "double-loop: {f}");
    // A threshold below what any policy attains (every policy has action-1 share ≥ 0).
    let r = run(
        d.path(),
        &constrained("algorithm2", -0.05),
        &[("two.json", TWO_STATE)],
        &["solve"],
        1,
    );
    assert_eq!(r["status"], "infeasible");
    assert!(
        r["objective"].as_f64().unwrap().abs() < 1e-9,
        "smallest value 0"
    );
}

#[test]
fn s_rect_l2_with_a_binding_floor_stays_in_the_simplex() {
    // Uniform rows over 3 states with floor 0.3: nature can move only 0.1 of each row, all of
    // it to the worst state (the radius 0.2 allows it), so V = c_π + γ (0.3 Σ V + 0.1 max V):
    // V(0) = 3.137 in closed form.
    let u = "0.3333333333333333, 0.3333333333333333, 0.3333333333333334";
    let model = format!(
        "{{\"gamma\": 0.9, \"initial\": [1.0, 0.0, 0.0], \"transitions\": [[[{u}],[{u}]],[[{u}],[{u}]],[[{u}],[{u}]]], \"cost\": [[1.0, 0.5], [0.2, 0.0], [0.3, 0.9]]}}"
    );
    let p = "[mdp]\nsource = \"json\"\npath = \"m.json\"\n\
             [ambiguity]\nset = \"s-rect-l2\"\nradius = 0.2\nsupport = \"full\"\nfloor = 0.3\n";
    let policy = "{\"policy\": [[0, 1], [0.05, 0.95], [1, 0]]}";
    let d = tempfile::tempdir().unwrap();
    std::fs::write(d.path().join("pol.json"), policy).unwrap();
    let pol = d.path().join("pol.json");
    let pol = pol.to_str().unwrap();
    let r = run(
        d.path(),
        p,
        &[("m.json", &model)],
        &["evaluate", "--policy", pol],
        0,
    );
    assert!(
        (r["worst_case"].as_f64().unwrap() - 3.137).abs() < 1e-9,
        "{}",
        r["worst_case"]
    );
    for s in r["kernel"]["p"].as_array().unwrap() {
        for row in s.as_array().unwrap() {
            let sum: f64 = floats(row).iter().sum();
            assert!((sum - 1.0).abs() < 1e-12, "row sums to {sum}");
        }
    }
    let r = run(
        d.path(),
        p,
        &[("m.json", &model)],
        &["certify", "--policy", pol],
        0,
    );
    assert!(
        r["gap"].as_f64().unwrap() >= -1e-9,
        "negative gap {}",
        r["gap"]
    );
}
