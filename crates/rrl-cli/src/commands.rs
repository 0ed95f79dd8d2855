//! `solve`, `evaluate`, `convert` and `bench`: parse, call the library, print.

use std::path::Path;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context, Result};

use rrl::io::problem::{self, LoadedProblem};
use rrl::io::result::Solution;
use rrl::solve::dispatch;
use rrl::solve::{JsonlLog, Limits, Observer, Status};

use crate::{output, progress};

fn exit_for(status: Status) -> ExitCode {
    match status {
        Status::Converged | Status::Finished => ExitCode::SUCCESS,
        _ => ExitCode::from(1),
    }
}

fn print_summary(s: &Solution, lp: &LoadedProblem) {
    println!("{}", s.message);
    let unit = if s.objective_sense == "reward" {
        " (reward)"
    } else {
        ""
    };
    println!(
        "  {}: objective {:.9}{unit}, worst case of the policy {:.9}, {} iterations, {:.3} s",
        s.algorithm, s.objective, s.worst_case, s.iterations, s.seconds
    );
    if let (Some(lb), Some(gap)) = (s.lower_bound, s.gap) {
        println!("  lower bound {lb:.9}, gap {gap:.3e}");
    }
    if let Some(v) = &s.values {
        let shown: Vec<String> = v.iter().take(8).map(|x| format!("{x:.6}")).collect();
        let more = if v.len() > 8 { ", ..." } else { "" };
        println!("  values: [{}{more}]", shown.join(", "));
    }
    let _ = lp;
}

/// The result with its kernel in the form asked for (sparse unless `--dense-kernel`).
fn kernel_form(mut s: Solution, lp: &LoadedProblem, dense: bool) -> Result<Solution> {
    if dense {
        s.kernel = s
            .kernel
            .to_dense(lp.mdp.n_states())
            .map_err(anyhow::Error::msg)?;
    }
    Ok(s)
}

/// Streams the result JSON into place (never a copy of it in memory): one line per top-level
/// key, its value compact, so that a 100,000-state kernel is not four million lines.
fn write_result(out: &Path, s: &Solution) -> Result<()> {
    use serde::Serialize;
    output::write_stream(out, |w| {
        let mut ser = serde_json::Serializer::with_formatter(&mut *w, TopLevelLines::default());
        s.serialize(&mut ser).map_err(std::io::Error::other)?;
        w.write_all(b"\n")
    })
}

/// A JSON formatter that breaks lines between the top-level object's entries only.
#[derive(Default)]
struct TopLevelLines {
    depth: usize,
}

impl serde_json::ser::Formatter for TopLevelLines {
    fn begin_object<W: ?Sized + std::io::Write>(&mut self, w: &mut W) -> std::io::Result<()> {
        self.depth += 1;
        w.write_all(b"{")
    }
    fn end_object<W: ?Sized + std::io::Write>(&mut self, w: &mut W) -> std::io::Result<()> {
        self.depth -= 1;
        if self.depth == 0 {
            w.write_all(b"\n}")
        } else {
            w.write_all(b"}")
        }
    }
    fn begin_object_key<W: ?Sized + std::io::Write>(
        &mut self,
        w: &mut W,
        first: bool,
    ) -> std::io::Result<()> {
        match (first, self.depth) {
            (true, 1) => w.write_all(b"\n  "),
            (false, 1) => w.write_all(b",\n  "),
            (true, _) => Ok(()),
            (false, _) => w.write_all(b", "),
        }
    }
    fn begin_object_value<W: ?Sized + std::io::Write>(&mut self, w: &mut W) -> std::io::Result<()> {
        w.write_all(b": ")
    }
}

/// `rrl solve`.
pub fn solve(
    file: &Path,
    out: Option<&Path>,
    algorithm: Option<&str>,
    seed: Option<u64>,
    log: Option<&Path>,
    (certify, dense_kernel): (bool, bool),
    quiet: bool,
) -> Result<ExitCode> {
    let lp = problem::load(file)?;
    let mut bar = progress::Bar::new(quiet);
    let staged_log = log.map(output::Staged::new).transpose()?;
    let mut jsonl = match &staged_log {
        Some(s) => Some(JsonlLog::new(std::io::BufWriter::new(s.create()?))),
        None => None,
    };
    let solution = {
        let mut observers: Vec<&mut dyn Observer> = Vec::new();
        if bar.is_shown() {
            observers.push(&mut bar);
        }
        if let Some(j) = jsonl.as_mut() {
            observers.push(j);
        }
        dispatch::solve(&lp, algorithm, seed, &mut observers, Limits::default())?
    };
    if let (Some(mut j), Some(staged), Some(path)) = (jsonl, staged_log, log) {
        if let Some(e) = j.error.take() {
            return Err(e).context(format!("writing {}", path.display()));
        }
        drop(j);
        staged.commit()?;
    }
    let mut solution = solution;
    if certify {
        dispatch::add_certificate(&lp, &mut solution)?;
    }
    let solution = kernel_form(solution, &lp, dense_kernel && out.is_some())?;
    if let Some(out) = out {
        write_result(out, &solution)?;
    }
    if !quiet {
        print_summary(&solution, &lp);
        if let Some(out) = out {
            println!("  wrote {}", out.display());
        }
    }
    Ok(exit_for(solution.status))
}

/// `rrl evaluate` (worst case of a policy) and `rrl certify` (the same plus a lower bound).
pub fn policy_command(
    file: &Path,
    policy: &Path,
    out: Option<&Path>,
    (certify, dense_kernel): (bool, bool),
    quiet: bool,
) -> Result<ExitCode> {
    let lp = problem::load(file)?;
    // The file's text (a result file may be 100 MB) goes before the evaluation starts.
    let pi = {
        let text = output::read_input(policy)?;
        rrl::io::result::read_policy(&text, &lp.mdp, &policy.display().to_string())
            .map_err(anyhow::Error::msg)?
    };
    let mut solution = dispatch::evaluate(&lp, &pi)?;
    if certify {
        solution.command = "certify".into();
        dispatch::add_certificate(&lp, &mut solution)?;
    }
    let solution = kernel_form(solution, &lp, dense_kernel && out.is_some())?;
    if let Some(out) = out {
        write_result(out, &solution)?;
    }
    if !quiet {
        print_summary(&solution, &lp);
        if let Some(out) = out {
            println!("  wrote {}", out.display());
        }
    }
    Ok(exit_for(solution.status))
}

/// Model formats of `rrl convert`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    Craam,
    Json,
    Npy,
}

fn format_of(path: &Path) -> Option<Format> {
    match path.extension().and_then(|e| e.to_str()) {
        Some("csv") => Some(Format::Craam),
        Some("json") => Some(Format::Json),
        _ if path.is_dir() => Some(Format::Npy),
        _ => None,
    }
}

/// `rrl convert`.
pub fn convert(
    input: &Path,
    output_path: &Path,
    to: Option<Format>,
    gamma: Option<f64>,
    quiet: bool,
) -> Result<ExitCode> {
    let mdp = if input.extension().and_then(|e| e.to_str()) == Some("toml") {
        problem::load(input)?.mdp
    } else {
        let need_gamma = || {
            gamma.with_context(|| {
                format!(
                    "{}: --gamma is needed for this model format",
                    input.display()
                )
            })
        };
        match format_of(input) {
            Some(Format::Craam) => {
                let text = output::read_input(input)?;
                rrl::io::craam::parse(&text, need_gamma()?)
                    .with_context(|| input.display().to_string())?
            }
            Some(Format::Json) => {
                let text = output::read_input(input)?;
                rrl::io::model_json::parse(&text, gamma)
                    .with_context(|| input.display().to_string())?
            }
            Some(Format::Npy) => rrl::io::npy::read_dir(input, need_gamma()?)?,
            None => bail!(
                "{}: unknown model format (use .csv for CRAAM, .json, a folder of .npy files, or a .toml problem)",
                input.display()
            ),
        }
    };
    let fmt = to.or_else(|| format_of(output_path)).with_context(|| {
        format!(
            "{}: cannot tell the output format; name it .csv or .json, or pass --to",
            output_path.display()
        )
    })?;
    match fmt {
        Format::Craam => output::write_text(output_path, &rrl::io::craam::write(&mdp))?,
        Format::Json => {
            output::write_text(output_path, &(rrl::io::model_json::write(&mdp) + "\n"))?
        }
        Format::Npy => output::write_dir(output_path, &rrl::io::npy::write_dir(&mdp))?,
    }
    if !quiet {
        println!(
            "wrote {} ({} states, {} actions, {:?} sense)",
            output_path.display(),
            mdp.n_states(),
            mdp.n_actions(),
            mdp.sense()
        );
    }
    Ok(ExitCode::SUCCESS)
}

/// `rrl bench`: built-in timings on seeded instances (no files needed).
pub fn bench(quick: bool) -> Result<ExitCode> {
    use rrl::ambiguity::{build, Radius, Support};
    use rrl::model::generators::garnet;
    use rrl::robust::{Nature, RobustMdp};
    use rrl::solve::robust_dp::{self, DpMethod, DpSettings};

    let reps = if quick { 1 } else { 5 };
    let threads = rayon::current_num_threads();
    println!(
        "rrl {} bench: {} worker threads, {} CPUs, median of {reps} runs",
        rrl::VERSION,
        threads,
        std::thread::available_parallelism().map_or(0, |n| n.get())
    );
    let time = |f: &mut dyn FnMut() -> String| -> (f64, String) {
        let mut ts = Vec::new();
        let mut note = String::new();
        for _ in 0..reps {
            let t = Instant::now();
            note = f();
            ts.push(t.elapsed().as_secs_f64());
        }
        ts.sort_by(f64::total_cmp);
        (ts[ts.len() / 2], note)
    };
    let sizes: &[(usize, usize, usize)] = if quick {
        &[(50, 20, 50)]
    } else {
        &[(100, 100, 100), (1000, 10, 10)]
    };
    for &(ns, na, b) in sizes {
        let mdp = garnet(ns, na, b, 0.99, 1);
        for (set, method) in [
            ("s-rect-l1", DpMethod::PartialPolicyIteration),
            ("sa-rect-l1", DpMethod::PartialPolicyIteration),
            ("s-rect-l1", DpMethod::GaussSeidel),
        ] {
            let s = build(
                set,
                mdp.kernel(),
                &Radius::Scalar(0.1),
                Support::Nominal,
                0.0,
            )?;
            let (t, note) = time(&mut || {
                let r = robust_dp::solve(
                    RobustMdp::new(&mdp, s.as_ref(), Nature::Adversarial),
                    DpSettings {
                        method,
                        tolerance: 1e-6,
                        ..DpSettings::default()
                    },
                )
                .expect("valid settings");
                format!(
                    "{:?}, {} iterations, bound {:.1e}",
                    r.status, r.iterations, r.error_bound
                )
            });
            println!(
                "  garnet {ns}x{na} ({b} next), {set} 0.1, {:<11} {:>9.3} s   {note}",
                method.name(),
                t
            );
        }
    }
    let mut preset = rrl::preset::PaperAppendixA::new();
    if quick {
        preset = preset.quick();
    }
    let (t, note) = time(&mut || {
        let alg = rrl::solve::Algorithm1::new(
            &preset.problem,
            &preset.set,
            preset.settings.clone(),
            preset.theta0.clone(),
            preset.xi0.clone(),
        )
        .expect("the preset is valid");
        let r = rrl::solve::run(alg, &mut [], Limits::default()).expect("the preset runs");
        format!("{} sampled transitions", r.samples)
    });
    println!(
        "  paper-appendix-a algorithm1{} {t:>9.3} s   {note}",
        if quick { " (quick)" } else { "" }
    );
    Ok(ExitCode::SUCCESS)
}
