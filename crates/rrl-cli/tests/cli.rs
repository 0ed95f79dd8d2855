//! The real `rrl` binary: every command, every example, every bad-input case (exit code,
//! message, and no output file left behind).

use std::path::PathBuf;

mod common;

use assert_cmd::Command;
use common::*;

fn rrl() -> Command {
    let mut c = Command::cargo_bin("rrl").unwrap();
    c.arg("--quiet");
    c
}

fn examples() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../examples")
}

#[test]
fn every_example_solves() {
    let dir = tempfile::tempdir().unwrap();
    let mut n = 0;
    for entry in std::fs::read_dir(examples()).unwrap() {
        let path = entry.unwrap().path();
        // Problem files only (sweep files, `sweep-*.toml`, are Python's).
        let name = path.file_name().unwrap().to_string_lossy().to_string();
        if path.extension().and_then(|e| e.to_str()) != Some("toml") || name.starts_with("sweep-") {
            continue;
        }
        let out = dir.path().join(format!(
            "{}.json",
            path.file_stem().unwrap().to_string_lossy()
        ));
        rrl()
            .arg("solve")
            .arg(&path)
            .arg("--out")
            .arg(&out)
            .assert()
            .success();
        let r = read_json(&out);
        for key in [
            "status",
            "objective",
            "worst_case",
            "policy",
            "kernel",
            "occupancy",
            "iterations",
            "seconds",
            "settings",
            "rrl_version",
        ] {
            assert!(r.get(key).is_some(), "{}: no {key}", path.display());
        }
        let pol = r["policy"].as_array().unwrap();
        for row in pol {
            let s: f64 = floats(row).iter().sum();
            assert!(
                (s - 1.0).abs() < 1e-9,
                "{}: policy row sums to {s}",
                path.display()
            );
        }
        assert_eq!(r["kernel"]["format"], "sparse");
        assert_eq!(r["kernel"]["p"].as_array().unwrap().len(), pol.len());
        assert_eq!(r["kernel"]["next"].as_array().unwrap().len(), pol.len());
        n += 1;
    }
    assert!(n >= 10, "only {n} examples");
}

#[test]
fn known_answers_through_the_binary() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("r.json");
    // The public two-state check: robust optimum 3.36, values (3.36, 2.16), π(1|s) = (1, 0).
    rrl()
        .args(["solve"])
        .arg(examples().join("two-state.toml"))
        .arg("-o")
        .arg(&out)
        .assert()
        .success();
    let r = read_json(&out);
    let v = floats(&r["values"]);
    assert!(
        (v[0] - 3.36).abs() < 1e-9 && (v[1] - 2.16).abs() < 1e-9,
        "{v:?}"
    );
    assert!((r["objective"].as_f64().unwrap() - 3.36).abs() < 1e-9);
    assert!((r["worst_case"].as_f64().unwrap() - 3.36).abs() < 1e-9);
    assert_eq!(floats(&r["policy"][0]), vec![0.0, 1.0]);
    assert_eq!(floats(&r["policy"][1]), vec![1.0, 0.0]);
    // CRAAM's chain.
    rrl()
        .args(["solve"])
        .arg(examples().join("craam-chain.toml"))
        .arg("-o")
        .arg(&out)
        .assert()
        .success();
    let v = floats(&read_json(&out)["values"]);
    for (a, b) in v.iter().zip([8.91, 9.9, 11.0]) {
        assert!((a - b).abs() < 1e-8, "{v:?}");
    }
    // Sutton and Barto: V*(A) = 24.4, for every DP method.
    for alg in ["ppi", "robust-vi", "robust-vi-gs", "robust-mpi"] {
        rrl()
            .args(["solve", "--algorithm", alg])
            .arg(examples().join("grid-world.toml"))
            .arg("-o")
            .arg(&out)
            .assert()
            .success();
        let r = read_json(&out);
        assert_eq!(format!("{:.1}", floats(&r["values"])[1]), "24.4", "{alg}");
        assert_eq!(r["algorithm"], alg);
    }
}

#[test]
fn evaluate_a_policy_file() {
    let dir = tempfile::tempdir().unwrap();
    let res = dir.path().join("r.json");
    rrl()
        .arg("solve")
        .arg(examples().join("two-state.toml"))
        .arg("-o")
        .arg(&res)
        .assert()
        .success();
    let ev = dir.path().join("e.json");
    rrl()
        .arg("evaluate")
        .arg(examples().join("two-state.toml"))
        .arg("--policy")
        .arg(&res)
        .arg("-o")
        .arg(&ev)
        .assert()
        .success();
    let e = read_json(&ev);
    assert!((e["worst_case"].as_f64().unwrap() - 3.36).abs() < 1e-9);
    assert_eq!(e["command"], "evaluate");
    // A uniform policy on a convex utility: the worst case is at least the nominal value.
    let pol = dir.path().join("p.json");
    let rows: Vec<Vec<f64>> = vec![vec![1.0 / 3.0; 3]; 8];
    std::fs::write(&pol, serde_json::json!({ "policy": rows }).to_string()).unwrap();
    rrl()
        .arg("evaluate")
        .arg(examples().join("garnet-exploration.toml"))
        .arg("--policy")
        .arg(&pol)
        .arg("-o")
        .arg(&ev)
        .assert()
        .success();
    let e = read_json(&ev);
    assert_eq!(e["algorithm"], "successive-linearization");
    assert!(e["worst_case"].as_f64().unwrap().is_finite());
}

#[test]
fn convert_between_formats() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let csv = examples().join("data/chain.csv");
    rrl()
        .arg("convert")
        .arg(&csv)
        .arg(d.join("m.json"))
        .args(["--gamma", "0.9"])
        .assert()
        .success();
    rrl()
        .arg("convert")
        .arg(d.join("m.json"))
        .arg(d.join("npy"))
        .args(["--to", "npy"])
        .assert()
        .success();
    assert!(d.join("npy/P.npy").exists() && d.join("npy/r.npy").exists());
    rrl()
        .arg("convert")
        .arg(d.join("npy"))
        .arg(d.join("back.json"))
        .args(["--gamma", "0.9"])
        .assert()
        .success();
    let a = read_json(&d.join("m.json"));
    let b = read_json(&d.join("back.json"));
    assert_eq!(a["transitions"], b["transitions"]);
    assert_eq!(a["reward"], b["reward"]);
    // A problem file's domain as a CRAAM file: RiverSwim has 22 listed transitions.
    rrl()
        .arg("convert")
        .arg(examples().join("river-swim.toml"))
        .arg(d.join("rs.csv"))
        .assert()
        .success();
    let text = std::fs::read_to_string(d.join("rs.csv")).unwrap();
    assert_eq!(text.lines().count(), 1 + 22);
    // Each line keeps its own transition's reward (CRAAM's file lists 10000 on 5,1,5).
    assert!(text.contains("5,1,5,0.3,10000.0"), "{text}");
}

#[test]
fn log_plot_and_bench() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("log.jsonl");
    rrl()
        .arg("solve")
        .arg(examples().join("garnet-exploration.toml"))
        .arg("--log")
        .arg(&log)
        .assert()
        .success();
    let lines = std::fs::read_to_string(&log).unwrap();
    assert_eq!(lines.lines().count(), 1 + 20 + 20);
    let fig = dir.path().join("f.png");
    rrl()
        .arg("plot")
        .arg(&log)
        .arg("-o")
        .arg(&fig)
        .assert()
        .success();
    assert_eq!(&std::fs::read(&fig).unwrap()[..4], b"\x89PNG");
    let out = Command::cargo_bin("rrl")
        .unwrap()
        .args(["bench", "--quick"])
        .assert()
        .success();
    let text = String::from_utf8(out.get_output().stdout.clone()).unwrap();
    assert!(
        text.contains("ppi") && text.contains("paper-appendix-a"),
        "{text}"
    );
}

/// `[solver] log_every` thins the log (the start, every N-th iteration, the last) and changes
/// nothing else: the records kept are the full log's, and the result is the same, bit for bit.
#[test]
fn log_every_thins_the_log_and_nothing_else() {
    let dir = tempfile::tempdir().unwrap();
    let base = std::fs::read_to_string(examples().join("garnet-exploration.toml"))
        .unwrap()
        .replace("mode = \"exact\"", "mode = \"sampled\"");
    let mut runs = Vec::new();
    for every in [None, Some(7), Some(0)] {
        let p = dir.path().join(format!("p{every:?}.toml"));
        let mut text = base.clone();
        if let Some(n) = every {
            text.push_str(&format!("log_every = {n}\n"));
        }
        std::fs::write(&p, text).unwrap();
        let (out, log) = (dir.path().join("r.json"), dir.path().join("l.jsonl"));
        rrl()
            .arg("solve")
            .arg(&p)
            .arg("-o")
            .arg(&out)
            .arg("--log")
            .arg(&log)
            .assert()
            .success();
        let mut result = read_json(&out);
        for key in ["seconds", "settings"] {
            result.as_object_mut().unwrap().remove(key);
        }
        let records: Vec<serde_json::Value> = std::fs::read_to_string(&log)
            .unwrap()
            .lines()
            .map(|l| {
                let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
                v.as_object_mut().unwrap().remove("seconds");
                v
            })
            .collect();
        runs.push((result, records));
    }
    let (full_result, full) = &runs[0];
    assert_eq!(full.len(), 1 + 20 + 20);
    // Records are numbered 0..=40 across both phases: the start, every 7th, the last.
    let kept: Vec<usize> = (0..=40).filter(|i| i % 7 == 0 || *i == 40).collect();
    assert_eq!(runs[1].1.len(), kept.len());
    for (rec, &i) in runs[1].1.iter().zip(&kept) {
        assert_eq!(rec, &full[i], "record {i}");
    }
    assert_eq!(runs[2].1, vec![full[0].clone(), full[40].clone()]);
    for (result, _) in &runs[1..] {
        assert_eq!(result, full_result);
    }
}

#[test]
fn seeds_reproduce_whatever_the_thread_count() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("p.toml");
    let text = std::fs::read_to_string(examples().join("garnet-exploration.toml"))
        .unwrap()
        .replace("mode = \"exact\"", "mode = \"sampled\"");
    std::fs::write(&p, text).unwrap();
    let mut pols = Vec::new();
    for (threads, seed) in [("1", "5"), ("2", "5"), ("2", "6")] {
        let out = dir.path().join(format!("r{threads}{seed}.json"));
        rrl()
            .arg("--threads")
            .arg(threads)
            .arg("solve")
            .arg(&p)
            .args(["--seed", seed])
            .arg("-o")
            .arg(&out)
            .assert()
            .success();
        pols.push(read_json(&out)["policy"].clone());
    }
    assert_eq!(pols[0], pols[1]);
    assert_ne!(pols[0], pols[2]);
}

#[test]
fn not_converging_exits_one_and_still_writes() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("p.toml");
    std::fs::write(&p, "[mdp]\nsource = \"river-swim\"\ngamma = 0.99\n[solver]\nalgorithm = \"robust-vi\"\nmax_iterations = 3\n").unwrap();
    let out = dir.path().join("r.json");
    rrl()
        .arg("solve")
        .arg(&p)
        .arg("-o")
        .arg(&out)
        .assert()
        .code(1);
    let r = read_json(&out);
    assert_eq!(r["status"], "max-iterations");
    assert!(r["message"].as_str().unwrap().contains("did not converge"));
}

/// Runs `solve` on a problem text (with extra files) and checks exit 2, the message, and that
/// no result file appears.
fn bad_problem(text: &str, files: &[(&str, &str)], expect: &[&str]) {
    let dir = tempfile::tempdir().unwrap();
    for (name, body) in files {
        std::fs::write(dir.path().join(name), body).unwrap();
    }
    let p = dir.path().join("bad.toml");
    std::fs::write(&p, text).unwrap();
    let out = dir.path().join("r.json");
    let a = Command::cargo_bin("rrl")
        .unwrap()
        .arg("solve")
        .arg(&p)
        .arg("-o")
        .arg(&out)
        .assert()
        .code(2);
    let err = String::from_utf8(a.get_output().stderr.clone()).unwrap();
    for e in expect {
        assert!(err.contains(e), "expected {e:?} in: {err}");
    }
    assert!(err.contains("bad.toml"), "the file is not named: {err}");
    assert!(!out.exists(), "a result was written");
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(
        leftovers.len(),
        1 + files.len(),
        "stray files: {leftovers:?}"
    );
}

#[test]
fn bad_input_is_named_and_writes_nothing() {
    bad_problem(
        "[mdp]\nsource = \"grid-world\"\ncolour = 3\n",
        &[],
        &["[mdp]", "colour"],
    );
    bad_problem(
        "[mdp]\nsource = \"grid-world\"\n[extra]\n",
        &[],
        &["extra", "unknown section"],
    );
    bad_problem(
        "[mdp]\nsource = \"tic-tac-toe\"\n",
        &[],
        &["[mdp] source", "tic-tac-toe"],
    );
    bad_problem(
        "[mdp]\nsource = \"grid-world\"\n[ambiguity]\nset = \"s-rect-l1\"\nradius = -0.1\n",
        &[],
        &["[ambiguity]", "radius -0.1", "state 0"],
    );
    bad_problem("[mdp]\nsource = \"grid-world\"\n[ambiguity]\nset = \"sa-rect-l1\"\nradius = 0.1\nfloor = 0.6\n", &[], &["floor", "(s=0, a=0)"]);
    bad_problem(
        "[mdp]\nsource = \"craam\"\npath = \"missing.csv\"\ngamma = 0.9\n",
        &[],
        &["[mdp] path", "missing.csv"],
    );
    bad_problem(
        "[mdp]\nsource = \"craam\"\npath = \"m.csv\"\n",
        &[("m.csv", "0,0,0,1,0\n")],
        &["[mdp] gamma", "required"],
    );
    bad_problem(
        "[mdp]\nsource = \"craam\"\npath = \"m.csv\"\ngamma = 0.9\n",
        &[(
            "m.csv",
            "idstatefrom,idaction,idstateto,probability,reward\n0,0,0,1,0\n0,1,0,one,0\n",
        )],
        &["m.csv", "line 3", "probability", "one"],
    );
    bad_problem(
        "[mdp]\nsource = \"craam\"\npath = \"m.csv\"\ngamma = 0.9\n",
        &[(
            "m.csv",
            "idstatefrom,idaction,idoutcome,idstateto,probability,reward\n0,0,0,0,1,0\n",
        )],
        &["idoutcome"],
    );
    bad_problem(
        "[mdp]\nsource = \"craam\"\npath = \"m.csv\"\ngamma = 0.9\n",
        &[("m.csv", "0,0,0,0.5,0\n0,0,1,0.3,0\n1,0,1,1,0\n")],
        &["(s=0, a=0)", "0.8"],
    );
    bad_problem(
        "[mdp]\nsource = \"grid-world\"\ninitial = 40\n",
        &[],
        &["[mdp] initial", "state 40"],
    );
    bad_problem("[mdp]\nsource = \"grid-world\"\n[utility]\nkind = \"state-entropy\"\n[solver]\nalgorithm = \"ppi\"\n", &[], &["linear utilities only", "state-entropy"]);
    bad_problem(
        "[mdp]\nsource = \"grid-world\"\n[solver]\nalgorithm = \"ppi\"\ntolerence = 1e-6\n",
        &[],
        &["[solver]", "tolerence"],
    );
    bad_problem("[mdp\nsource = 1\n", &[], &["(syntax)"]);
    bad_problem(
        "[mdp]\nsource = \"grid-world\"\n[utility]\nkind = \"kl-imitation\"\n",
        &[],
        &["expert_policy"],
    );
    bad_problem(
        "[mdp]\nsource = \"river-swim\"\ngamma = 0.9\nsense = \"cost\"\n",
        &[],
        &["[mdp] sense", "reward"],
    );
    bad_problem(
        "[mdp]\nsource = \"garnet\"\ngamma = 1.5\n",
        &[],
        &["gamma", "1.5"],
    );
}

#[test]
fn bad_policy_files_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("e.json");
    for (body, expect) in [
        (
            r#"{"policy": [[0.5, 0.5]]}"#,
            "1 rows, the model has 2 states",
        ),
        (
            r#"{"policy": [[0.5, 0.5], [0.7, 0.7]]}"#,
            "state 1 sums to 1.4",
        ),
        (
            r#"{"policy": [[0.5, 0.5], [1.5, -0.5]]}"#,
            "(s=1, a=1) = -0.5",
        ),
        (r#"{"values": []}"#, "no \"policy\" field"),
        (
            r#"{"kernel": [1], "policy": [[0.5, "x"]]}"#,
            "field policy: invalid type",
        ),
        (
            r#"{"policy": [[0.5, 0.5], [0.5, 0.5]]"#,
            "EOF while parsing",
        ),
    ] {
        let pol = dir.path().join("pol.json");
        std::fs::write(&pol, body).unwrap();
        let a = Command::cargo_bin("rrl")
            .unwrap()
            .arg("evaluate")
            .arg(examples().join("two-state.toml"))
            .arg("--policy")
            .arg(&pol)
            .arg("-o")
            .arg(&out)
            .assert()
            .code(2);
        let err = String::from_utf8(a.get_output().stderr.clone()).unwrap();
        assert!(err.contains(expect) && err.contains("pol.json"), "{err}");
        assert!(!out.exists());
    }
}

#[test]
fn the_paper_example_is_the_reproduce_run() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("r.json");
    rrl()
        .arg("solve")
        .arg(examples().join("paper-appendix-a.toml"))
        .arg("-o")
        .arg(&out)
        .assert()
        .success();
    let rep = dir.path().join("rep");
    rrl()
        .arg("reproduce")
        .arg("--out")
        .arg(&rep)
        .assert()
        .success();
    let summary = read_json(&rep.join("summary.json"));
    assert_eq!(read_json(&out)["policy"], summary["policy"]);
}

#[test]
fn certify_and_the_global_methods() {
    let dir = tempfile::tempdir().unwrap();
    let res = dir.path().join("r.json");
    let two = examples().join("two-state.toml");
    for alg in ["algorithm2", "double-loop", "ppi"] {
        rrl()
            .args(["solve", "--certify", "--algorithm", alg])
            .arg(&two)
            .arg("-o")
            .arg(&res)
            .assert()
            .success();
        let r = read_json(&res);
        assert!(
            (r["worst_case"].as_f64().unwrap() - 3.36).abs() < 1e-9,
            "{alg}"
        );
        assert!(
            (r["lower_bound"].as_f64().unwrap() - 3.36).abs() < 1e-6,
            "{alg}"
        );
        assert!(r["gap"].as_f64().unwrap().abs() < 1e-6, "{alg}");
    }
    let cert = dir.path().join("c.json");
    rrl()
        .arg("certify")
        .arg(&two)
        .arg("--policy")
        .arg(&res)
        .arg("-o")
        .arg(&cert)
        .assert()
        .success();
    let c = read_json(&cert);
    assert_eq!(c["command"], "certify");
    assert!(c["gap"].as_f64().unwrap().abs() < 1e-6);
    // A convex problem: the bounds bracket, the gap is reported.
    rrl()
        .args(["solve", "--certify"])
        .arg(examples().join("robust-entropy-algorithm2.toml"))
        .arg("-o")
        .arg(&res)
        .assert()
        .success();
    let r = read_json(&res);
    let (up, lo) = (
        r["worst_case"].as_f64().unwrap(),
        r["lower_bound"].as_f64().unwrap(),
    );
    assert!(lo <= up + 1e-9, "lower {lo} above upper {up}");
}

#[test]
fn values_use_the_utilitys_own_cost() {
    // A reward of 1 everywhere set in [utility]: every policy's value is 1/(1−γ) = 10, whatever
    // the grid world's own rewards, for the DP and for Algorithm 1.
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("p.toml");
    let ones = vec![vec![1.0; 4]; 25];
    let text = format!(
        "[mdp]\nsource = \"grid-world\"\n[utility]\nkind = \"linear\"\ncost = {}\n[solver]\nmode = \"exact\"\nk = 2\nk2 = 2\n",
        serde_json::to_string(&ones).unwrap()
    );
    std::fs::write(&p, text).unwrap();
    let out = dir.path().join("r.json");
    rrl()
        .args(["solve", "--algorithm", "algorithm1"])
        .arg(&p)
        .arg("-o")
        .arg(&out)
        .assert()
        .success();
    for v in floats(&read_json(&out)["values"]) {
        assert!((v - 10.0).abs() < 1e-8, "{v}");
    }
}

#[test]
fn an_output_that_cannot_be_written_is_exit_three() {
    // SPEC §1: 3 is an I/O or internal error; bad input stays 2.
    let dir = tempfile::tempdir().unwrap();
    let blocked = dir.path().join("file");
    std::fs::write(&blocked, "not a folder").unwrap();
    let a = rrl()
        .arg("solve")
        .arg(examples().join("two-state.toml"))
        .arg("--out")
        .arg(blocked.join("result.json"))
        .assert()
        .code(3);
    assert!(String::from_utf8_lossy(&a.get_output().stderr).contains("result.json"));
    rrl()
        .arg("solve")
        .arg(dir.path().join("missing.toml"))
        .assert()
        .code(2);
}

#[test]
fn kernels_are_sparse_unless_asked_and_evaluate_reads_sparse_results() {
    let dir = tempfile::tempdir().unwrap();
    let sparse = dir.path().join("s.json");
    let dense = dir.path().join("d.json");
    for (out, extra) in [(&sparse, None), (&dense, Some("--dense-kernel"))] {
        let mut c = rrl();
        c.arg("solve")
            .arg(examples().join("craam-chain.toml"))
            .arg("--out")
            .arg(out);
        if let Some(e) = extra {
            c.arg(e);
        }
        c.assert().success();
    }
    let (s, d) = (read_json(&sparse), read_json(&dense));
    assert_eq!(s["kernel"]["format"], "sparse");
    // Both forms list the same kernel: p[s][a][s'] = the sparse row's entry (0 elsewhere).
    let ns = d["kernel"].as_array().unwrap().len();
    for st in 0..ns {
        for a in 0..2 {
            let mut row = vec![0.0; ns];
            let next = s["kernel"]["next"][st][a].as_array().unwrap();
            let p = floats(&s["kernel"]["p"][st][a]);
            for (t, v) in next.iter().zip(p) {
                row[t.as_u64().unwrap() as usize] = v;
            }
            assert_eq!(row, floats(&d["kernel"][st][a]), "(s={st}, a={a})");
        }
    }
    // A sparse result is a policy file: evaluating it reproduces its values.
    let again = dir.path().join("e.json");
    rrl()
        .arg("evaluate")
        .arg(examples().join("craam-chain.toml"))
        .arg("--policy")
        .arg(&sparse)
        .arg("--out")
        .arg(&again)
        .assert()
        .success();
    let (v0, v1) = (floats(&s["values"]), floats(&read_json(&again)["values"]));
    for (a, b) in v0.iter().zip(&v1) {
        assert!((a - b).abs() < 1e-9, "{v0:?} vs {v1:?}");
    }
}

#[test]
fn a_dense_kernel_too_large_is_refused_and_nothing_written() {
    // 3000 × 6 × 3000 = 5.4e7 entries > 5e7: the sparse form only.
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("big.toml");
    std::fs::write(
        &p,
        "[mdp]\nsource = \"garnet\"\nstates = 3000\nactions = 6\nbranching = 2\ngamma = 0.9\n\
         [ambiguity]\nset = \"sa-rect-l1\"\nradius = 0.1\nsupport = \"nominal\"\n",
    )
    .unwrap();
    let out = dir.path().join("r.json");
    let a = rrl()
        .arg("solve")
        .arg(&p)
        .arg("--out")
        .arg(&out)
        .arg("--dense-kernel")
        .assert()
        .code(2);
    assert!(String::from_utf8_lossy(&a.get_output().stderr).contains("--dense-kernel"));
    assert!(!out.exists());
    rrl()
        .arg("solve")
        .arg(&p)
        .arg("--out")
        .arg(&out)
        .assert()
        .success();
    assert_eq!(read_json(&out)["kernel"]["format"], "sparse");
}

/// `rrl bench --scale` on two small sizes: every case is measured or marked (a case past the
/// limit is `timeout`, the command's larger sizes `skipped`), the growth exponent of a command
/// that finished both sizes is a number, and the table, JSON and both figures are written.
#[test]
fn bench_scale_writes_its_table_and_figures() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("scale");
    Command::cargo_bin("rrl")
        .unwrap()
        .args([
            "bench", "--scale", "--sizes", "20,40", "--limit", "1.5", "--out",
        ])
        .arg(&out)
        .assert()
        .success();
    let rows = read_json(&out.join("scale.json"));
    let rows = rows.as_array().unwrap();
    assert_eq!(rows.len(), 6 * 2);
    for r in rows {
        let outcome = r["outcome"].as_str().unwrap();
        assert!(["ok", "timeout", "skipped"].contains(&outcome), "{r}");
        if outcome == "ok" {
            assert!(r["seconds"].as_f64().unwrap() > 0.0, "{r}");
            assert!(r["peak_mib"].as_f64().unwrap() > 1.0, "{r}");
        }
    }
    // PPI finishes both sizes in well under the limit.
    assert!(rows
        .iter()
        .filter(|r| r["case"].as_str().unwrap().starts_with("solve ppi"))
        .all(|r| r["outcome"] == "ok"));
    let table = std::fs::read_to_string(out.join("scale.md")).unwrap();
    assert!(
        table.contains("| solve ppi, s-rect-l1 0.1 |") && table.contains("S^"),
        "{table}"
    );
    assert_eq!(
        &std::fs::read(out.join("scale.png")).unwrap()[..4],
        b"\x89PNG"
    );
    assert!(std::fs::read_to_string(out.join("scale.svg"))
        .unwrap()
        .contains("<svg"));
}

/// The rough edges of the string layer, each through the binary with its exit code.
#[test]
fn typed_problem_rough_edges() {
    let dir = tempfile::tempdir().unwrap();
    let two_state = examples().join("two-state.toml");
    // Every algorithm is listed (from the enum).
    let a = rrl()
        .args(["solve", "--algorithm", "foo"])
        .arg(&two_state)
        .assert()
        .code(2);
    let err = String::from_utf8_lossy(&a.get_output().stderr).to_string();
    for name in [
        "ppi",
        "robust-vi",
        "robust-vi-gs",
        "robust-mpi",
        "algorithm1",
        "algorithm2",
        "double-loop",
    ] {
        assert!(err.contains(name), "{name} missing: {err}");
    }
    // A key of another source, a value of the wrong type, a negative bound: exit 2, located.
    for (text, words) in [
        (
            "[mdp]\nsource = \"garnet\"\ncapacity = 3\ngamma = 0.9\n",
            vec!["bad.toml:3:1", "[mdp] capacity", "garnet"],
        ),
        (
            "[mdp]\nsource = \"garnet\"\ngamma = 0.9\n[solver]\ntolerance = \"tight\"\n",
            vec!["bad.toml:5:13", "[solver] tolerance", "expected f64"],
        ),
        (
            "[mdp]\nsource = \"river-swim\"\ngamma = 0.9\n[policy]\nparameterization = \"log-linear\"\nbound = -1\nfeatures = [[[1.0],[0.0]],[[1.0],[0.0]],[[1.0],[0.0]],[[1.0],[0.0]],[[1.0],[0.0]],[[1.0],[0.0]]]\n[utility]\nkind = \"state-entropy\"\n",
            vec!["[policy] bound", "-1"],
        ),
    ] {
        let p = dir.path().join("bad.toml");
        std::fs::write(&p, text).unwrap();
        let a = rrl().arg("solve").arg(&p).assert().code(2);
        let err = String::from_utf8_lossy(&a.get_output().stderr).to_string();
        for w in words {
            assert!(err.contains(w), "expected {w:?} in {err}");
        }
    }
    // --algorithm algorithm2 on a file with Algorithm 1 keys: the new algorithm's defaults
    // (a note says so), no error.
    let p = dir.path().join("a1.toml");
    std::fs::write(
        &p,
        "[mdp]\nsource = \"river-swim\"\ngamma = 0.9\n[ambiguity]\nset = \"s-rect-l1\"\nradius = 0.05\n[utility]\nkind = \"state-entropy\"\noccupancy = \"normalized\"\n[solver]\nalgorithm = \"algorithm1\"\nk2 = 3\n",
    )
    .unwrap();
    let a = Command::cargo_bin("rrl")
        .unwrap()
        .args(["solve", "--algorithm", "algorithm2"])
        .arg(&p)
        .assert();
    let out = a.get_output();
    assert!(
        matches!(out.status.code(), Some(0 | 1)),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stderr).contains("set aside"));
    // `-o -` writes the result JSON to stdout, the same document as a file.
    let file = dir.path().join("r.json");
    rrl()
        .arg("solve")
        .arg(&two_state)
        .arg("-o")
        .arg(&file)
        .assert()
        .success();
    let a = rrl()
        .arg("solve")
        .arg(&two_state)
        .args(["-o", "-"])
        .assert()
        .success();
    let mut on_stdout: serde_json::Value = serde_json::from_slice(&a.get_output().stdout).unwrap();
    let mut from_file = read_json(&file);
    for v in [&mut from_file, &mut on_stdout] {
        v["seconds"] = serde_json::Value::Null;
    }
    assert_eq!(on_stdout, from_file);
    // A destination that is not a regular file is written in place: /dev/null stays a
    // device; a symbolic link stays a link and its target gets the result.
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        rrl()
            .arg("solve")
            .arg(&two_state)
            .args(["-o", "/dev/null"])
            .assert()
            .success();
        assert!(std::fs::metadata("/dev/null")
            .unwrap()
            .file_type()
            .is_char_device());
        let target = dir.path().join("target.json");
        std::fs::write(&target, "old").unwrap();
        let link = dir.path().join("link.json");
        std::os::unix::fs::symlink(&target, &link).unwrap();
        rrl()
            .arg("solve")
            .arg(&two_state)
            .arg("-o")
            .arg(&link)
            .assert()
            .success();
        assert!(std::fs::symlink_metadata(&link)
            .unwrap()
            .file_type()
            .is_symlink());
        assert!(read_json(&target)["objective"].is_number());
    }
    // --quiet silences every command, bench included.
    let a = rrl().args(["bench", "--quick"]).assert().success();
    assert!(a.get_output().stdout.is_empty());
    // Shell completions.
    let a = rrl().args(["completions", "bash"]).assert().success();
    assert!(String::from_utf8_lossy(&a.get_output().stdout).contains("rrl"));
}

/// `support = "full"` on a sparse 10,000-state Garnet: the note names the size of nature's
/// kernel before the set is built. The policy file is missing, so the run stops there (exit 2,
/// before the 4·10^8-entry set is built); `--quiet` drops the note.
#[test]
fn full_support_on_a_sparse_model_is_noted_before_the_set_is_built() {
    let dir = tempfile::tempdir().unwrap();
    let problem = dir.path().join("full.toml");
    std::fs::write(
        &problem,
        "[mdp]\nsource = \"garnet\"\nstates = 10000\nactions = 4\nbranching = 10\nseed = 1\n\
         gamma = 0.99\n[ambiguity]\nset = \"s-rect-l1\"\nradius = 0.1\n",
    )
    .unwrap();
    let missing = dir.path().join("missing.json");
    let run = |quiet: bool| {
        let mut c = Command::cargo_bin("rrl").unwrap();
        if quiet {
            c.arg("--quiet");
        }
        let out = c
            .arg("evaluate")
            .arg(&problem)
            .arg("--policy")
            .arg(&missing)
            .assert()
            .code(2);
        String::from_utf8(out.get_output().stderr.clone()).unwrap()
    };
    let stderr = run(false);
    let note = stderr.lines().next().unwrap_or_default();
    assert!(
        note.starts_with("note: ")
            && note.contains("full.toml: [ambiguity] support = \"full\"")
            && note.contains("400,000,000 entries"),
        "{stderr}"
    );
    assert!(stderr.contains("missing.json"), "{stderr}");
    assert!(!run(true).contains("note:"));
}
