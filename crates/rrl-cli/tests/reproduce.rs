//! The real `rrl` binary: `reproduce` and `plot`.

use assert_cmd::Command;
use serde_json::Value;

fn rrl() -> Command {
    Command::cargo_bin("rrl").unwrap()
}

fn strip_seconds(log: &str) -> Vec<Value> {
    log.lines()
        .map(|l| {
            let mut v: Value = serde_json::from_str(l).unwrap();
            v.as_object_mut().unwrap().remove("seconds");
            v
        })
        .collect()
}

#[test]
fn reproduce_quick_writes_log_summary_and_figures() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let assert = rrl()
        .args(["reproduce", "--quick", "--out"])
        .arg(&out)
        .assert()
        .success();
    let stdout = String::from_utf8(assert.get_output().stdout.clone()).unwrap();
    assert!(
        stdout.contains("50 outer iterations, 3120000 sampled transitions"),
        "{stdout}"
    );
    let log = std::fs::read_to_string(out.join("log.jsonl")).unwrap();
    let recs = strip_seconds(&log);
    assert_eq!(recs.len(), 1 + 20 + 30);
    assert_eq!(recs[0]["phase"], 1);
    assert_eq!(recs[50]["phase"], 2);
    assert_eq!(recs[50]["samples"], 3_120_000);
    let summary: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    for key in ["settings", "seed", "final", "samples", "seconds", "version"] {
        assert!(summary.get(key).is_some(), "summary lacks {key}");
    }
    assert_eq!(summary["samples"], 3_120_000);
    assert_eq!(summary["settings"]["k"], 20);
    let png = std::fs::read(out.join("figure.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let svg = std::fs::read_to_string(out.join("figure.svg")).unwrap();
    assert!(svg.contains("<svg") && svg.contains("sampled transitions"));
    // No staging files left behind.
    let names: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(names.iter().all(|n| !n.contains("partial")), "{names:?}");
}

#[test]
fn reproduce_is_identical_on_one_and_two_threads() {
    let dir = tempfile::tempdir().unwrap();
    let mut logs = Vec::new();
    for threads in ["1", "2"] {
        let out = dir.path().join(threads);
        rrl()
            .env("RAYON_NUM_THREADS", threads)
            .args(["reproduce", "--quick", "--quiet", "--seed", "7", "--out"])
            .arg(&out)
            .assert()
            .success();
        logs.push(strip_seconds(
            &std::fs::read_to_string(out.join("log.jsonl")).unwrap(),
        ));
        let s: Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap())
                .unwrap();
        logs.push(vec![s["policy"].clone(), s["final"].clone()]);
    }
    assert_eq!(logs[0], logs[2]);
    assert_eq!(logs[1], logs[3]);
}

#[test]
fn reproduce_exact_quick_decreases_the_norm() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("exact");
    rrl()
        .args(["reproduce", "--quick", "--exact", "--quiet", "--out"])
        .arg(&out)
        .assert()
        .success();
    let s: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(s["mode"], "exact");
    assert_eq!(s["samples"], 0);
    let (a, b) = (
        s["initial"]["grad_map_total"].as_f64().unwrap(),
        s["final"]["grad_map_total"].as_f64().unwrap(),
    );
    assert!(a / b > 5.0, "{a} -> {b}");
}

#[test]
fn plot_redraws_a_log_and_rejects_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    rrl()
        .args(["reproduce", "--quick", "--exact", "--quiet", "--out"])
        .arg(&out)
        .assert()
        .success();
    let fig = dir.path().join("again.svg");
    rrl()
        .arg("plot")
        .arg(out.join("log.jsonl"))
        .arg("-o")
        .arg(&fig)
        .assert()
        .success();
    assert!(std::fs::read_to_string(&fig).unwrap().contains("<svg"));

    // A missing log: exit 2, a message naming the file, no figure.
    let missing = dir.path().join("nope.jsonl");
    let fig2 = dir.path().join("f.png");
    let a = rrl()
        .arg("plot")
        .arg(&missing)
        .arg("-o")
        .arg(&fig2)
        .assert()
        .code(2);
    assert!(String::from_utf8_lossy(&a.get_output().stderr).contains("nope.jsonl"));
    assert!(!fig2.exists());

    // A corrupt line: the message names the line.
    let bad = dir.path().join("bad.jsonl");
    std::fs::write(&bad, "{\"phase\":1}\n").unwrap();
    let a = rrl()
        .arg("plot")
        .arg(&bad)
        .arg("-o")
        .arg(&fig2)
        .assert()
        .code(2);
    assert!(String::from_utf8_lossy(&a.get_output().stderr).contains("line 1"));
    assert!(!fig2.exists());

    // An unknown figure format: exit 2, nothing written.
    let bmp = dir.path().join("f.bmp");
    let a = rrl()
        .arg("plot")
        .arg(out.join("log.jsonl"))
        .arg("-o")
        .arg(&bmp)
        .assert()
        .code(2);
    assert!(String::from_utf8_lossy(&a.get_output().stderr).contains("use .png or .svg"));
    assert!(std::fs::read_dir(dir.path()).unwrap().all(|e| !e
        .unwrap()
        .file_name()
        .to_string_lossy()
        .contains("f.bmp")));
}

/// `--compare` runs exact, score, baseline and model-based on the same preset: one log each,
/// one figure, and a table in summary.json and on stdout whose numbers are the logs'.
#[test]
fn reproduce_compare_writes_the_table_logs_and_figure() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("cmp");
    let assert = rrl()
        .args([
            "reproduce",
            "--quick",
            "--compare",
            "--budget",
            "2",
            "--out",
        ])
        .arg(&out)
        .assert()
        .success();
    let stdout = String::from_utf8(assert.get_output().stdout.clone()).unwrap();
    let summary: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    let table = summary["table"].as_array().unwrap();
    let names: Vec<&str> = table.iter().map(|r| r["name"].as_str().unwrap()).collect();
    assert_eq!(names, ["exact", "score", "baseline", "model-based"]);
    let exact_final = table[0]["final_norm"].as_f64().unwrap();
    for row in table {
        let name = row["name"].as_str().unwrap();
        assert!(stdout.contains(name), "{stdout}");
        let log =
            strip_seconds(&std::fs::read_to_string(out.join(format!("log-{name}.jsonl"))).unwrap());
        assert_eq!(log.len(), 51, "{name}");
        let last = &log[50];
        let total = last["grad_map_theta"]
            .as_f64()
            .unwrap()
            .hypot(last["grad_map_xi"].as_f64().unwrap());
        let f = row["final_norm"].as_f64().unwrap();
        assert!((total - f).abs() <= 1e-12 * f, "{name}: {total} vs {f}");
        let ratio = row["ratio_to_exact"].as_f64().unwrap();
        assert!((ratio - f / exact_final).abs() < 1e-12, "{name}");
        // Twice the paper's batches: 2 * 3,120,000 transitions for every sampled run.
        let expected = if name == "exact" { 0 } else { 6_240_000 };
        assert_eq!(row["samples"], expected, "{name}");
        assert_eq!(last["samples"], expected, "{name}");
    }
    let runs = summary["runs"].as_array().unwrap();
    assert_eq!(runs[3][1]["settings"]["estimator"], "model-based");
    assert_eq!(runs[3][1]["settings"]["ema"], 0.2);
    assert_eq!(runs[0][1]["mode"], "exact");
    assert_eq!(runs[1][1]["settings"]["groups"][0]["m_lambda"], 30);
    let png = std::fs::read(out.join("figure.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let svg = std::fs::read_to_string(out.join("figure.svg")).unwrap();
    assert!(svg.contains("model-based") && svg.contains("baseline"));
}

/// The default estimator is the paper's, and the run's settings say which ran; bad
/// estimator options are bad input (exit 2) and write nothing.
#[test]
fn reproduce_estimator_options_are_checked() {
    let dir = tempfile::tempdir().unwrap();
    for (args, needle) in [
        (&["--budget", "0"][..], "--budget must be positive"),
        (&["--budget", "nan"][..], "--budget must be positive"),
        (&["--ema", "1.5"][..], "--ema must be in [0, 1]"),
        (&["--compare", "--exact"][..], "cannot be used with"),
        (&["--estimator", "magic"][..], "invalid value 'magic'"),
    ] {
        let out = dir.path().join("bad");
        let assert = rrl()
            .args(["reproduce", "--quick", "--quiet", "--out"])
            .arg(&out)
            .args(args)
            .assert()
            .code(2);
        let stderr = String::from_utf8(assert.get_output().stderr.clone()).unwrap();
        assert!(stderr.contains(needle), "{args:?}: {stderr}");
        assert!(!out.exists(), "{args:?} wrote {}", out.display());
    }
    let out = dir.path().join("mb");
    rrl()
        .args([
            "reproduce",
            "--quick",
            "--quiet",
            "--estimator",
            "model-based",
            "--out",
        ])
        .arg(&out)
        .assert()
        .success();
    let s: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(s["settings"]["estimator"], "model-based");
    assert_eq!(s["settings"]["jackknife"], true);
    assert_eq!(s["settings"]["ema"], 0.0);
    assert_eq!(s["samples"], 3_120_000);
}
