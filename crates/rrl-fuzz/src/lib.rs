//! A mutation fuzzer for rrl's readers, on stable Rust (issue 16).
//!
//! Each [`Target`] feeds bytes to one reader — CRAAM CSV, `.npy` arrays (as a model folder),
//! JSON models, problem files (parsed and, for the built-in sources, built), policy files —
//! and any panic is a crash. Inputs are mutations of a seed corpus taken from `examples/`
//! (byte flips, insertions, deletions, repeated or swapped lines, numbers replaced by
//! boundary values such as `nan`, `-1`, `4294967296` or `1e308`, splices of two seeds), drawn
//! from a ChaCha8 stream so a run is reproducible from its seed. Models are capped at
//! [`MEMORY_LIMIT`] bytes through [`rrl::model::limits::set_memory_limit`], so that a valid but
//! huge size is refused as rrl refuses it on a small machine.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;
use std::time::{Duration, Instant};

use rand::{Rng, RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The memory cap on models while fuzzing (64 MiB).
pub const MEMORY_LIMIT: u64 = 64 << 20;

/// One reader under test.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Target {
    /// `rrl::model::craam::parse`.
    Craam,
    /// `rrl::model::npy::read_files` on a folder whose `P.npy` or `c.npy` is the input.
    Npy,
    /// `rrl::model::json::parse`.
    JsonModel,
    /// `rrl::io::problem::from_toml`, then `build` for sources that read no file.
    Problem,
    /// `rrl::problem::read_policy` against the two-state example model.
    Policy,
}

/// Every target.
pub const TARGETS: [Target; 5] = [
    Target::Craam,
    Target::Npy,
    Target::JsonModel,
    Target::Problem,
    Target::Policy,
];

const NPY_P: &[u8] = include_bytes!("../../rrl/tests/data/npy/c-order-f8/P.npy");
const NPY_C: &[u8] = include_bytes!("../../rrl/tests/data/npy/c-order-f8/c.npy");

impl Target {
    /// The target's name on the command line and in file names.
    pub fn name(self) -> &'static str {
        match self {
            Target::Craam => "craam",
            Target::Npy => "npy",
            Target::JsonModel => "json-model",
            Target::Problem => "problem",
            Target::Policy => "policy",
        }
    }

    /// The target named `name`.
    pub fn from_name(name: &str) -> Option<Target> {
        TARGETS.into_iter().find(|t| t.name() == name)
    }

    /// The seed corpus (from `examples/` and the test data), embedded at build time.
    pub fn corpus(self) -> Vec<Vec<u8>> {
        let v = |items: &[&[u8]]| items.iter().map(|b| b.to_vec()).collect();
        match self {
            Target::Craam => v(&[
                include_bytes!("../../../examples/data/chain.csv"),
                include_bytes!("../../../examples/data/lottery.csv"),
            ]),
            Target::Npy => v(&[
                NPY_P,
                NPY_C,
                include_bytes!("../../rrl/tests/data/npy/big-endian/P.npy"),
                include_bytes!("../../rrl/tests/data/npy/fortran-order/P.npy"),
                include_bytes!("../../rrl/tests/data/npy/integers-and-mask/available.npy"),
                include_bytes!("../../rrl/tests/data/npy/unsigned-mask/P.npy"),
            ]),
            Target::JsonModel => v(&[include_bytes!("../../../examples/data/two-state.json")]),
            Target::Problem => v(&[
                include_bytes!("../../../examples/constrained-two-state.toml"),
                include_bytes!("../../../examples/exploration-with-cost.toml"),
                include_bytes!("../../../examples/frozen-lake.toml"),
                include_bytes!("../../../examples/garnet-exploration.toml"),
                include_bytes!("../../../examples/grid-world.toml"),
                include_bytes!("../../../examples/imitation.toml"),
                include_bytes!("../../../examples/inventory.toml"),
                include_bytes!("../../../examples/machine-replacement.toml"),
                include_bytes!("../../../examples/paper-appendix-a.toml"),
                include_bytes!("../../../examples/river-swim.toml"),
                include_bytes!("../../../examples/robust-entropy-algorithm2.toml"),
                include_bytes!("../../../examples/two-state.toml"),
            ]),
            Target::Policy => v(&[
                br#"{"policy": [[0.5, 0.5], [1.0, 0.0]]}"#,
                br#"{"status": "converged", "objective": 1.5, "policy": [[0.25, 0.75], [0, 1]], "values": [1.0, 2.0]}"#,
            ]),
        }
    }

    /// Runs the reader on `input`; errors are fine, panics are crashes.
    pub fn run(self, input: &[u8]) {
        let text = || String::from_utf8_lossy(input).into_owned();
        match self {
            Target::Craam => {
                let _ = rrl::model::craam::parse(&text(), 0.9);
            }
            Target::Npy => {
                // The input is P.npy beside the corpus's c.npy, then c.npy beside its P.npy.
                for (p, c) in [(input, NPY_C), (NPY_P, input)] {
                    let _ = rrl::model::npy::read_files(Path::new("fuzz"), 0.9, |path| {
                        Ok(match path.file_name().and_then(|n| n.to_str()) {
                            Some("P.npy") => Some(p.to_vec()),
                            Some("c.npy") => Some(c.to_vec()),
                            _ => None,
                        })
                    });
                }
            }
            Target::JsonModel => {
                let _ = rrl::model::json::parse(&text(), None);
            }
            Target::Problem => {
                use rrl::problem::Source;
                if let Ok(spec) = rrl::io::problem::from_toml(&text(), "fuzz.toml") {
                    let reads_file = matches!(
                        spec.mdp.source,
                        Source::Craam { .. } | Source::Json { .. } | Source::Npy { .. }
                    );
                    if !reads_file {
                        let _ = spec.build();
                    }
                    let _ = rrl::io::problem::to_toml(&spec);
                }
            }
            Target::Policy => {
                let mdp = two_state();
                let _ = rrl::problem::read_policy(&text(), &mdp, "fuzz.json");
            }
        }
    }
}

fn two_state() -> rrl::model::Mdp {
    static MDP: std::sync::OnceLock<rrl::model::Mdp> = std::sync::OnceLock::new();
    MDP.get_or_init(|| {
        rrl::model::json::parse(include_str!("../../../examples/data/two-state.json"), None)
            .expect("the example model")
    })
    .clone()
}

/// Boundary values a mutated number may become.
const NUMBERS: &[&str] = &[
    "0",
    "-0",
    "1",
    "-1",
    "2",
    "-0.5",
    "1.5",
    "0.999999",
    "1e-300",
    "1e308",
    "-1e308",
    "1e309",
    "nan",
    "NaN",
    "inf",
    "-inf",
    "4294967295",
    "4294967296",
    "2147483648",
    "9223372036854775807",
    "18446744073709551616",
    "4095511568",
    "65536",
    "\"0.9\"",
    "",
    "1.0.0",
    "0x10",
];

/// One mutation of a corpus entry (or a splice of two) into `out`.
pub fn mutate(rng: &mut ChaCha8Rng, corpus: &[Vec<u8>], out: &mut Vec<u8>) {
    out.clear();
    out.extend_from_slice(&corpus[rng.random_range(0..corpus.len())]);
    let rounds = 1 + rng.random_range(0..4);
    for _ in 0..rounds {
        let n = out.len();
        match rng.random_range(0..9) {
            // Flip a bit.
            0 if n > 0 => {
                let i = rng.random_range(0..n);
                out[i] ^= 1 << rng.random_range(0..8);
            }
            // Replace a byte with an interesting one.
            1 if n > 0 => {
                let i = rng.random_range(0..n);
                out[i] = *[
                    b'0', b'9', b'-', b'.', b',', b'\n', b'"', b'[', b']', b'=', 0xff, 0,
                ]
                .get(rng.random_range(0..12))
                .expect("in range");
            }
            // Delete a span.
            2 if n > 0 => {
                let i = rng.random_range(0..n);
                let len = rng.random_range(0..(n - i).min(16) + 1);
                out.drain(i..i + len);
            }
            // Duplicate a span in place.
            3 if n > 0 => {
                let i = rng.random_range(0..n);
                let len = rng.random_range(0..(n - i).min(64) + 1);
                let span: Vec<u8> = out[i..i + len].to_vec();
                let at = rng.random_range(0..=out.len());
                out.splice(at..at, span);
            }
            // Repeat or drop a whole line.
            4 => {
                let lines: Vec<&[u8]> = out.split(|&b| b == b'\n').collect();
                if !lines.is_empty() {
                    let k = rng.random_range(0..lines.len());
                    let mut new: Vec<Vec<u8>> = lines.iter().map(|l| l.to_vec()).collect();
                    if rng.random_range(0..2) == 0 {
                        new.insert(k, lines[k].to_vec());
                    } else {
                        new.remove(k);
                    }
                    *out = new.join(&b'\n');
                }
            }
            // Replace a number with a boundary value.
            5 | 6 => replace_number(rng, out),
            // Truncate.
            7 if n > 0 => out.truncate(rng.random_range(0..n)),
            // Splice in a piece of another entry.
            _ => {
                let other = &corpus[rng.random_range(0..corpus.len())];
                if !other.is_empty() {
                    let i = rng.random_range(0..other.len());
                    let len = rng.random_range(0..(other.len() - i).min(128) + 1);
                    let at = rng.random_range(0..=out.len());
                    out.splice(at..at, other[i..i + len].iter().copied());
                }
            }
        }
    }
}

/// Replaces one run of number characters in `out` with a value from [`NUMBERS`].
fn replace_number(rng: &mut ChaCha8Rng, out: &mut Vec<u8>) {
    let is_num = |b: u8| b.is_ascii_digit() || b == b'.' || b == b'-' || b == b'e';
    let starts: Vec<usize> = (0..out.len())
        .filter(|&i| out[i].is_ascii_digit() && (i == 0 || !is_num(out[i - 1])))
        .collect();
    if starts.is_empty() {
        return;
    }
    let i = starts[rng.random_range(0..starts.len())];
    let mut j = i;
    while j < out.len() && is_num(out[j]) {
        j += 1;
    }
    let value = NUMBERS[rng.random_range(0..NUMBERS.len())].as_bytes();
    out.splice(i..j, value.iter().copied());
}

/// A crash: the input and the panic's message.
#[derive(Clone, Debug)]
pub struct Crash {
    /// The input that panicked.
    pub input: Vec<u8>,
    /// The panic's message and location.
    pub message: String,
}

/// What a fuzz run did.
#[derive(Clone, Debug, Default)]
pub struct Report {
    /// Inputs run.
    pub runs: u64,
    /// Seconds it took.
    pub seconds: f64,
    /// The crashes found (at most [`MAX_CRASHES`] kept).
    pub crashes: Vec<Crash>,
}

/// Crashes a run keeps before it stops.
pub const MAX_CRASHES: usize = 20;

thread_local! {
    static LAST_PANIC: std::cell::RefCell<Option<String>> = const { std::cell::RefCell::new(None) };
}

/// Installs a panic hook that records the message (with its location) instead of printing it,
/// for the panics [`fuzz`] catches.
fn quiet_panics() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        std::panic::set_hook(Box::new(|info| {
            let loc = info
                .location()
                .map(|l| format!(" at {}:{}", l.file(), l.line()))
                .unwrap_or_default();
            let msg = info
                .payload()
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| info.payload().downcast_ref::<String>().cloned())
                .unwrap_or_default();
            LAST_PANIC.with(|p| *p.borrow_mut() = Some(format!("{msg}{loc}")));
        }));
    });
}

/// Runs `input` through `target`, returning the panic's message if it panicked.
pub fn run_one(target: Target, input: &[u8]) -> Option<String> {
    quiet_panics();
    rrl::model::limits::set_memory_limit(Some(MEMORY_LIMIT));
    let outcome = catch_unwind(AssertUnwindSafe(|| target.run(input)));
    outcome.err().map(|_| {
        LAST_PANIC
            .with(|p| p.borrow_mut().take())
            .unwrap_or_default()
    })
}

/// Fuzzes `target` with `runs` mutated inputs from the stream `seed`, or until `time` has
/// passed; stops early after [`MAX_CRASHES`] crashes.
pub fn fuzz(target: Target, seed: u64, runs: u64, time: Duration) -> Report {
    let corpus = target.corpus();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ (target as u64) << 32);
    let clock = Instant::now();
    let mut report = Report::default();
    let mut input = Vec::new();
    // Every seed as it is, first.
    for c in &corpus {
        if let Some(message) = run_one(target, c) {
            report.crashes.push(Crash {
                input: c.clone(),
                message,
            });
        }
    }
    // RRL_FUZZ_TRACE=FILE writes each input there before it runs: after an abort (a failed
    // allocation, a stack overflow) the file holds the input that caused it.
    let trace = std::env::var_os("RRL_FUZZ_TRACE");
    while report.runs < runs && clock.elapsed() < time && report.crashes.len() < MAX_CRASHES {
        mutate(&mut rng, &corpus, &mut input);
        if let Some(t) = &trace {
            let _ = std::fs::write(t, &input);
        }
        if let Some(message) = run_one(target, &input) {
            report.crashes.push(Crash {
                input: input.clone(),
                message,
            });
        }
        report.runs += 1;
        if report.runs % 4096 == 0 {
            let _ = rng.next_u64();
        }
    }
    report.seconds = clock.elapsed().as_secs_f64();
    report
}
