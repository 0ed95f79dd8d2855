//! `solve`, `evaluate`, `convert` and `bench`: parse, call the library, print.

use std::path::Path;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context, Result};

use rrl::io::problem;
use rrl::io::result::Solution;
use rrl::problem::{AlgorithmName, Built, JsonlLog, Limits, Observer, ProblemSpec, Report, Status};

use crate::{output, progress};

/// 0 for a run that converged or finished, 1 for any other status.
pub(crate) fn exit_for(status: Status) -> ExitCode {
    match status {
        Status::Converged | Status::Finished => ExitCode::SUCCESS,
        _ => ExitCode::from(1),
    }
}

/// The summary, on stdout (on stderr when the result JSON goes to stdout).
fn print_summary(s: &Report, to_stderr: bool) {
    let mut lines = vec![s.message.clone()];
    let unit = if s.objective_sense == rrl::problem::ObjectiveSense::Reward {
        " (reward)"
    } else {
        ""
    };
    lines.push(format!(
        "  {}: objective {:.9}{unit}, worst case of the policy {:.9}, {} iterations, {:.3} s",
        s.algorithm, s.objective, s.worst_case, s.iterations, s.seconds
    ));
    if let Some(c) = s.certificate {
        lines.push(format!(
            "  lower bound {:.9}, gap {:.3e}",
            c.lower_bound, c.gap
        ));
    }
    if let Some(v) = &s.values {
        let shown: Vec<String> = v.iter().take(8).map(|x| format!("{x:.6}")).collect();
        let more = if v.len() > 8 { ", ..." } else { "" };
        lines.push(format!("  values: [{}{more}]", shown.join(", ")));
    }
    for l in lines {
        if to_stderr {
            eprintln!("{l}");
        } else {
            println!("{l}");
        }
    }
}

/// Streams the result JSON into a staged file (never a copy of it in memory): one line per top-level
/// key, its value compact, so that a 100,000-state kernel is not four million lines.
fn stage_result(out: &Path, s: &Solution) -> Result<Option<output::Staged>> {
    output::stage_stream(out, |w| s.write_json(w))
}

/// Writes the result of `report` on `built` to `out` (`-`: stdout) and prints the summary.
fn finish(
    report: &Report,
    built: &Built,
    out: Option<&Path>,
    dense_kernel: bool,
    quiet: bool,
    mut files: output::StagedSet,
) -> Result<ExitCode> {
    if let Some(out) = out {
        let solution =
            Solution::from_report(report, &built.spec, dense_kernel).map_err(anyhow::Error::msg)?;
        if let Some(staged) = stage_result(out, &solution)? {
            files.push(staged);
        }
    }
    files.commit()?;
    let to_stdout = out.is_some_and(output::is_stdout);
    if !quiet {
        print_summary(report, to_stdout);
        if let Some(out) = out.filter(|o| !output::is_stdout(o)) {
            println!("  wrote {}", out.display());
        }
    }
    Ok(exit_for(report.status))
}

/// The problem's model, with the problem's note (if any) printed before the set is built: a
/// set far larger than its model takes a while.
fn model_noted(spec: &ProblemSpec, file: &Path, quiet: bool) -> Result<rrl::model::Mdp> {
    let mdp = spec.build_model()?;
    if let (Some(note), false) = (spec.note_for(&mdp), quiet) {
        eprintln!("note: {}: {note}", file.display());
    }
    Ok(mdp)
}

/// `rrl solve`.
pub fn solve(
    file: &Path,
    out: Option<&Path>,
    algorithm: Option<AlgorithmName>,
    seed: Option<u64>,
    log: Option<&Path>,
    (certify, dense_kernel): (bool, bool),
    quiet: bool,
) -> Result<ExitCode> {
    let (mut spec, note) = problem::load_for(file, algorithm)?;
    if let (Some(note), false) = (note, quiet) {
        eprintln!("note: {}: {note}", file.display());
    }
    if let Some(seed) = seed {
        spec.solver.seed = Some(seed);
    }
    let built = spec.build_on(model_noted(&spec, file, quiet)?)?;
    let mut bar = progress::Bar::new(quiet);
    let staged_log = log.map(output::Staged::new).transpose()?;
    let mut jsonl = match &staged_log {
        Some(s) => Some(JsonlLog::new(std::io::BufWriter::new(s.create()?))),
        None => None,
    };
    let mut report = {
        let mut observers: Vec<&mut dyn Observer> = Vec::new();
        if bar.is_shown() {
            observers.push(&mut bar);
        }
        if let Some(j) = jsonl.as_mut() {
            observers.push(j);
        }
        rrl::problem::solve(&built, &mut observers, Limits::default())?
    };
    let mut files = output::StagedSet::default();
    if let (Some(mut j), Some(staged), Some(path)) = (jsonl, staged_log, log) {
        if let Some(e) = j.error.take() {
            return Err(e).context(format!("writing {}", path.display()));
        }
        drop(j);
        files.push(staged);
    }
    if certify {
        rrl::problem::certify(&built, &mut report)?;
    }
    // The log and the result are renamed into place together, once both are written.
    finish(&report, &built, out, dense_kernel, quiet, files)
}

/// `rrl evaluate` (worst case of a policy) and `rrl certify` (the same plus a lower bound).
pub fn policy_command(
    file: &Path,
    policy: &Path,
    out: Option<&Path>,
    (certify, dense_kernel): (bool, bool),
    quiet: bool,
) -> Result<ExitCode> {
    let spec = problem::load(file)?;
    let mdp = model_noted(&spec, file, quiet)?;
    // The policy before the set (a bad file fails fast). The policy file streams by (a result
    // file may be 100 MB of kernel): only its policy stays.
    let pi = {
        let file = std::fs::File::open(policy)
            .map_err(|e| anyhow::anyhow!("reading {}: {e}", policy.display()))?;
        rrl::problem::read_policy_from(file, &mdp, &policy.display().to_string())
            .map_err(anyhow::Error::msg)?
    };
    let built = spec.build_on(mdp)?;
    let report = if certify {
        rrl::problem::certify_policy(&built, pi)?
    } else {
        rrl::problem::evaluate(&built, &pi)?
    };
    finish(
        &report,
        &built,
        out,
        dense_kernel,
        quiet,
        output::StagedSet::default(),
    )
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
        problem::load(input)?.build()?.mdp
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
                let f = std::fs::File::open(input)
                    .map_err(|e| anyhow::anyhow!("reading {}: {e}", input.display()))?;
                rrl::model::craam::read(f, need_gamma()?)
                    .with_context(|| input.display().to_string())?
            }
            Some(Format::Json) => {
                let text = output::read_input(input)?;
                rrl::model::json::parse(&text, gamma)
                    .with_context(|| input.display().to_string())?
            }
            Some(Format::Npy) => rrl::model::npy::read_dir(input, need_gamma()?)?,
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
        Format::Craam => output::write_text(output_path, &rrl::model::craam::write(&mdp))?,
        Format::Json => output::write_text(output_path, &(rrl::model::json::write(&mdp) + "\n"))?,
        Format::Npy => output::write_dir(output_path, &rrl::model::npy::write_dir(&mdp))?,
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

/// `rrl bench`: built-in timings on seeded instances (no files needed); the cases come from
/// the library.
pub fn bench(quick: bool, quiet: bool) -> Result<ExitCode> {
    let say = |line: String| {
        if !quiet {
            println!("{line}");
        }
    };
    let reps = if quick { 1 } else { 5 };
    say(format!(
        "rrl {} bench: {} worker threads, {} CPUs, median of {reps} runs",
        rrl::VERSION,
        rayon::current_num_threads(),
        std::thread::available_parallelism().map_or(0, |n| n.get())
    ));
    for case in rrl::bench::cases(quick) {
        let mut ts = Vec::new();
        let mut note = String::new();
        for _ in 0..reps {
            let t = Instant::now();
            note = case.run();
            ts.push(t.elapsed().as_secs_f64());
        }
        ts.sort_by(f64::total_cmp);
        say(format!(
            "  {} {:>9.3} s   {note}",
            case.name,
            ts[ts.len() / 2]
        ));
    }
    Ok(ExitCode::SUCCESS)
}
