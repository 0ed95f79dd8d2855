//! Issue 16: no input crashes the binary, every refusal is located, and interrupted runs leave
//! nothing half-written behind.

use std::path::{Path, PathBuf};
use std::process::{Command as Std, Stdio};
use std::time::Duration;

use assert_cmd::Command;

fn rrl() -> Command {
    let mut c = Command::cargo_bin("rrl").unwrap();
    c.env_remove("RUST_BACKTRACE");
    c
}

fn bin() -> PathBuf {
    assert_cmd::cargo::cargo_bin("rrl")
}

fn regressions() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../rrl-fuzz/regressions")
}

fn names(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

fn partials(dir: &Path) -> Vec<String> {
    names(dir)
        .into_iter()
        .filter(|n| n.contains(".partial-"))
        .collect()
}

#[test]
fn a_panic_is_one_line_and_exit_3() {
    let out = rrl().arg("__panic").assert().code(3);
    let stderr = String::from_utf8(out.get_output().stderr.clone()).unwrap();
    assert!(
        stderr.starts_with("error: internal error in rrl"),
        "{stderr}"
    );
    assert!(
        stderr.contains("please report") && stderr.contains("main.rs:"),
        "{stderr}"
    );
    assert_eq!(stderr.lines().count(), 1, "{stderr}");
}

/// A problem that runs for many seconds: Algorithm 1 on a 1,000-state Garnet.
fn long_problem(dir: &Path) -> PathBuf {
    let p = dir.join("long.toml");
    std::fs::write(
        &p,
        "[mdp]\nsource = \"garnet\"\nstates = 1000\nactions = 4\nbranching = 10\nseed = 7\n\
         gamma = 0.99\n[ambiguity]\nset = \"s-rect-l1\"\nradius = 0.1\nsupport = \"nominal\"\n\
         [utility]\nkind = \"state-entropy\"\n[solver]\nalgorithm = \"algorithm1\"\nk = 100000\n",
    )
    .unwrap();
    p
}

/// Starts `rrl solve` on [`long_problem`] in `dir`, writing `r.json` and `l.jsonl` there.
fn start_long_solve(dir: &Path) -> std::process::Child {
    let problem = long_problem(dir);
    Std::new(bin())
        .args(["--quiet", "solve"])
        .arg(&problem)
        .args(["--out", "r.json", "--log", "l.jsonl"])
        .current_dir(dir)
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

/// Waits (up to 5 s) until a run has staged a file in `dir`.
fn wait_until_staged(dir: &Path) {
    for _ in 0..200 {
        if !partials(dir).is_empty() {
            break;
        }
        std::thread::sleep(Duration::from_millis(25));
    }
}

fn signal(child: &std::process::Child, sig: i32) {
    // SAFETY: sending a signal to a child this test started.
    assert_eq!(unsafe { libc::kill(child.id() as libc::pid_t, sig) }, 0);
}

#[test]
fn sigint_and_sigterm_remove_staged_files() {
    for (sig, code) in [(libc::SIGTERM, 143), (libc::SIGINT, 130)] {
        let dir = tempfile::tempdir().unwrap();
        let mut child = start_long_solve(dir.path());
        wait_until_staged(dir.path());
        assert!(!partials(dir.path()).is_empty(), "nothing staged");
        signal(&child, sig);
        let status = child.wait().unwrap();
        assert_eq!(status.code(), Some(code), "signal {sig}");
        assert_eq!(names(dir.path()), ["long.toml"], "signal {sig}");
    }
}

#[test]
fn sigkill_leaves_the_previous_complete_folder_and_the_next_run_cleans_up() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    rrl()
        .args(["--quiet", "reproduce", "--quick", "--out"])
        .arg(&out)
        .assert()
        .success();
    let before: Vec<Vec<u8>> = ["summary.json", "log.jsonl", ".complete"]
        .iter()
        .map(|n| std::fs::read(out.join(n)).unwrap())
        .collect();
    // A long run (100 times the batches) into the same folder, killed while it computes.
    let mut child = Std::new(bin())
        .args([
            "--quiet",
            "reproduce",
            "--budget",
            "100",
            "--seed",
            "3",
            "--out",
        ])
        .arg(&out)
        .spawn()
        .unwrap();
    wait_until_staged(&out);
    std::thread::sleep(Duration::from_millis(200));
    signal(&child, libc::SIGKILL);
    child.wait().unwrap();
    assert!(!partials(&out).is_empty(), "the kill came after the run");
    // The destination files are the previous run's, whole, with its marker.
    for (n, b) in ["summary.json", "log.jsonl", ".complete"]
        .iter()
        .zip(&before)
    {
        assert_eq!(&std::fs::read(out.join(n)).unwrap(), b, "{n}");
    }
    // The next run succeeds and removes the killed run's staged files.
    rrl()
        .args(["--quiet", "reproduce", "--quick", "--seed", "1", "--out"])
        .arg(&out)
        .assert()
        .success();
    assert!(partials(&out).is_empty(), "{:?}", names(&out));
    assert_eq!(
        names(&out),
        [
            ".complete",
            "figure.png",
            "figure.svg",
            "log.jsonl",
            "summary.json"
        ]
    );
    // And a killed solve leaves no result behind.
    let mut child = start_long_solve(dir.path());
    std::thread::sleep(Duration::from_millis(500));
    signal(&child, libc::SIGKILL);
    child.wait().unwrap();
    let left = names(dir.path());
    assert!(
        !left.iter().any(|n| n == "r.json" || n == "l.jsonl"),
        "{left:?}"
    );
}

/// The bad values and messages of issue 16: each exits 2 naming the file, the key (with its
/// line) and the value, and writes nothing.
#[test]
fn bad_values_are_refused_with_located_messages() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(
        d.join("dup.csv"),
        "idstatefrom,idaction,idstateto,probability,reward\n0,1,1,-0.5,0\n0,1,1,1.5,0\n1,1,2,1,0\n2,1,2,1,0\n",
    )
    .unwrap();
    std::fs::write(
        d.join("two.json"),
        r#"{"gamma": 0.9, "initial": [1.0, 0.0], "transitions": [[[0.9, 0.1], [0.1, 0.9]], [[0.1, 0.9], [0.9, 0.1]]], "cost": [[1.0, 1.2], [0.0, 0.2]]}"#,
    )
    .unwrap();
    std::fs::create_dir(d.join("empty")).unwrap();
    let two = "[mdp]\nsource = \"json\"\npath = \"two.json\"\n";
    let river =
        |extra: &str| format!("[mdp]\nsource = \"river-swim\"\nstates = 6\ngamma = 0.9\n{extra}");
    let cases: Vec<(String, &str)> = vec![
        (
            "[mdp]\nsource = \"craam\"\npath = \"dup.csv\"\ngamma = 0.9\n".into(),
            "p.toml:3:1: [mdp] path: ",
        ),
        ("[mdp]\nsource = \"river-swim\"\nstates = 1\ngamma = 0.9\n".into(), "p.toml:3:1: [mdp] states: 1"),
        ("[mdp]\nsource = \"river-swim\"\nstates = 0\ngamma = 0.9\n".into(), "p.toml:3:1: [mdp] states: 0"),
        ("[mdp]\nsource = \"inventory\"\nprice = nan\ngamma = 0.9\n".into(), "p.toml:3:1: [mdp] price: NaN"),
        (
            format!("{two}[utility]\nkind = \"constrained\"\nform = \"quadratic-penalty\"\nconstraints = [{{ cost = [[0.0, 1.0], [0.0, 1.0]], threshold = nan }}]\n[solver]\nalgorithm = \"algorithm2\"\n"),
            "p.toml:7:51: [utility] constraints[0].threshold: NaN",
        ),
        (format!("{two}[utility]\nkind = \"state-entropy\"\nweight = nan\n"), "p.toml:6:1: [utility] weight"),
        ("[mdp]\nsource = \"river-swim\"\nstates = 6\ngamma = \"0.9\"\n".into(), "p.toml:4:9: [mdp] gamma: invalid type: string \"0.9\""),
        (river("[ambiguity]\nset = \"sa-rect-l1\"\nradius = 0.1\nsupport = \"partial\"\n"), "p.toml:8:11: [ambiguity] support: unknown variant `partial`"),
        (river("[utility]\nkind = \"state-entropy\"\noccupancy = \"weird\"\n"), "p.toml:7:13: [utility] occupancy: unknown variant `weird`"),
        (river("[solver]\nalgorithm = \"ppi\"\ntolerance = 0\n"), "p.toml:7:1: [solver] tolerance: 0: must be a positive number"),
        (river("[utility]\nkind = \"state-entropy\"\n[solver]\nalgorithm = \"algorithm1\"\nema = 2.0\n"), "p.toml:9:1: [solver] ema: 2"),
        (river("[ambiguity]\nset = \"none\"\nradius = -1\n"), "p.toml:7:1: [ambiguity] radius: -1: set \"none\" has no radius"),
        ("[mdp]\nsource = \"npy\"\npath = \"empty\"\ngamma = 0.9\n".into(), "P.npy: missing"),
        ("[mdp]\nsource = \"inventory\"\nmax_demand = 2147483648\ngamma = 0.9\n".into(), "p.toml:3:1: [mdp] max_demand: model too large"),
        (format!("{two}gamma = nan\n"), "p.toml:4:1: [mdp] gamma: gamma = NaN"),
        (
            format!("{two}[utility]\nkind = \"state-entropy\"\n[solver]\nalgorithm = \"algorithm2\"\ntolerance = nan\n"),
            "p.toml:8:1: [solver] tolerance: NaN",
        ),
        (
            format!("{two}[utility]\nkind = \"state-entropy\"\n[solver]\nalgorithm = \"double-loop\"\nevaluation = {{ tolerance = -1 }}\n"),
            "p.toml:8:16: [solver] evaluation.tolerance: -1",
        ),
    ];
    for (text, needle) in cases {
        let p = d.join("p.toml");
        std::fs::write(&p, &text).unwrap();
        let out = rrl()
            .current_dir(d)
            .args(["--quiet", "solve", "p.toml", "--out", "r.json"])
            .assert()
            .code(2);
        let stderr = String::from_utf8(out.get_output().stderr.clone()).unwrap();
        assert!(stderr.contains(needle), "{text}\n{stderr}");
        assert!(stderr.contains("p.toml"), "{stderr}");
        assert!(!d.join("r.json").exists(), "{text}");
        assert!(partials(d).is_empty());
    }
}

/// Every input the fuzzer ever crashed on, through the binary: exit 2, a located message.
#[test]
fn fuzzer_regressions_exit_2_with_located_messages() {
    let dir = tempfile::tempdir().unwrap();
    let mut n = 0;
    // `rrl convert INPUT o.json`: its exit code 2 and its message.
    let convert = |input: &Path| -> String {
        let out = rrl()
            .arg("convert")
            .arg(input)
            .arg(dir.path().join("o.json"))
            .args(["--gamma", "0.9"])
            .assert()
            .code(2);
        String::from_utf8(out.get_output().stderr.clone()).unwrap()
    };
    for e in std::fs::read_dir(regressions().join("craam")).unwrap() {
        let path = e.unwrap().path();
        let stderr = convert(&path);
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        assert!(
            stderr.contains(&name) && stderr.contains("line 1"),
            "{stderr}"
        );
        n += 1;
    }
    for e in std::fs::read_dir(regressions().join("problem")).unwrap() {
        let path = e.unwrap().path();
        let out = rrl().arg("solve").arg(&path).assert().code(2);
        let stderr = String::from_utf8(out.get_output().stderr.clone()).unwrap();
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        assert!(stderr.contains(&format!("{name}:")), "{stderr}");
        assert!(stderr.contains("model too large"), "{stderr}");
        n += 1;
    }
    let c = std::fs::read(
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../rrl/tests/data/npy/c-order-f8/c.npy"),
    )
    .unwrap();
    for e in std::fs::read_dir(regressions().join("npy")).unwrap() {
        let path = e.unwrap().path();
        let model = dir.path().join("model");
        std::fs::create_dir_all(&model).unwrap();
        std::fs::copy(&path, model.join("P.npy")).unwrap();
        std::fs::write(model.join("c.npy"), &c).unwrap();
        let stderr = convert(&model);
        assert!(stderr.contains("P.npy: "), "{stderr}");
        n += 1;
    }
    assert!(n >= 18, "{n}");
    assert!(!dir.path().join("o.json").exists());
}
