//! `rrl reproduce`: the paper's Appendix-A experiment, one run or the estimator comparison.

use std::path::Path;
use std::process::ExitCode;

use anyhow::{Context, Result};

use rrl::preset::{CompareRow, PaperAppendixA};
use rrl::solve::algorithm1::{Algorithm1, Algorithm1Result, Algorithm1Settings, Estimator};
use rrl::solve::{run, History, IterRecord, JsonlLog, Limits, Observer, Status};

use crate::{output, plot, progress};

/// `reproduce --estimator`.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum EstimatorArg {
    Score,
    Baseline,
    ModelBased,
}

/// The options of `rrl reproduce` that shape the preset.
#[derive(clap::Args)]
pub struct Options {
    /// A scaled-down run (a tenth of the outer iterations), for CI.
    #[arg(long)]
    pub quick: bool,
    /// Exact gradients (SPEC §5) in place of trajectory samples, same loop.
    #[arg(long)]
    pub exact: bool,
    /// Master seed of the trajectory streams.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Trajectories per batch in every sample group (default: the paper's 15/15/10/10).
    #[arg(long)]
    pub batch: Option<usize>,
    /// Multiply every batch size by X (rounded, at least 1), after --batch.
    #[arg(long, value_name = "X")]
    pub budget: Option<f64>,
    /// The sampled gradients' estimator: `score` (the paper's, unbiased), `baseline` (less
    /// a scalar baseline; unbiased for the steps Algorithm 1 takes, far less variance) or
    /// `model-based` (Theorem 1 at the kernel estimated from the sampled transitions, with a
    /// jackknife; consistent but biased, far less variance still).
    #[arg(long, value_enum, default_value = "score")]
    pub estimator: EstimatorArg,
    /// Exponential moving average of each sampled gradient with weight X (e.g. 0.2);
    /// default none (with --compare, 0.2 for model-based).
    #[arg(long, value_name = "X")]
    pub ema: Option<f64>,
}

impl Options {
    /// The preset with these options applied.
    fn preset(&self) -> Result<PaperAppendixA> {
        let mut preset = PaperAppendixA::new();
        if self.quick {
            preset = preset.quick();
        }
        if self.exact {
            preset = preset.exact();
        }
        if let Some(m) = self.batch {
            anyhow::ensure!(m >= 1, "--batch must be at least 1, got {m}");
            preset = preset.with_batch(m);
        }
        if let Some(x) = self.budget {
            anyhow::ensure!(
                x.is_finite() && x > 0.0,
                "--budget must be positive and finite, got {x}"
            );
            preset = preset.with_budget(x);
        }
        preset.settings.seed = self.seed;
        preset.settings.estimator = match self.estimator {
            EstimatorArg::Score => Estimator::Score,
            EstimatorArg::Baseline => Estimator::Baseline,
            EstimatorArg::ModelBased => Estimator::ModelBased,
        };
        if let Some(eta) = self.ema {
            anyhow::ensure!(
                (0.0..=1.0).contains(&eta),
                "--ema must be in [0, 1] (0: none), got {eta}"
            );
            preset.settings.ema = eta;
        }
        Ok(preset)
    }
}

/// Runs Algorithm 1 on the preset with `settings`, logging every record to `log_path`
/// (staged, for the caller to commit with the other files); returns the result, the records
/// and the staged log.
fn run_logged(
    preset: &PaperAppendixA,
    settings: Algorithm1Settings,
    log_path: &Path,
    quiet: bool,
) -> Result<(Algorithm1Result, Vec<IterRecord>, output::Staged)> {
    let log_tmp = output::Staged::new(log_path)?;
    let mut log = JsonlLog::new(std::io::BufWriter::new(log_tmp.create()?));
    let mut history = History::default();
    let mut bar = progress::Bar::new(quiet);
    let alg = Algorithm1::new(
        &preset.problem,
        &preset.set,
        settings,
        preset.theta0.clone(),
        preset.xi0.clone(),
    )?;
    let result = {
        let mut observers: Vec<&mut dyn Observer> = vec![&mut log, &mut history, &mut bar];
        run(alg, &mut observers, Limits::default())?
    };
    if let Some(e) = log.error.take() {
        return Err(e).context(format!("writing {}", log_path.display()));
    }
    drop(log);
    Ok((result, history.0, log_tmp))
}

/// The marker `rrl reproduce` writes into its folder after every other file is in place: a
/// folder without it holds an interrupted run's files (or none).
pub const MARKER: &str = ".complete";

/// Puts the staged files of a run into `out` together: the marker goes first, then every file
/// is renamed into place, then the marker is written again, naming the files.
fn commit_folder(out: &Path, files: output::StagedSet, names: &[String]) -> Result<()> {
    let marker = out.join(MARKER);
    match std::fs::remove_file(&marker) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(e).with_context(|| format!("removing {}", marker.display())),
    }
    files.commit()?;
    let text = serde_json::json!({ "version": rrl::VERSION, "files": names });
    output::write_text(&marker, &(text.to_string() + "\n"))
}

/// One run: log.jsonl, summary.json and figure.png/.svg.
pub fn single(options: &Options, out: &Path, quiet: bool) -> Result<ExitCode> {
    let preset = options.preset()?;
    let quick = options.quick;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut files = output::StagedSet::default();
    let (result, records, log) = run_logged(
        &preset,
        preset.settings.clone(),
        &out.join("log.jsonl"),
        quiet,
    )?;
    files.push(log);
    let first = &records[0];
    let summary = preset.summary(&result, first, quick);
    files.push(output::stage_text(
        &out.join("summary.json"),
        &(serde_json::to_string_pretty(&summary)? + "\n"),
    )?);
    let title = preset.title(quick);
    let figures = ["png", "svg"].map(|ext| out.join(format!("figure.{ext}")));
    for f in output::stage_figures(&figures, |tmp| plot::plot_records(&records, &title, tmp))? {
        files.push(f);
    }
    let names = ["log.jsonl", "summary.json", "figure.png", "figure.svg"].map(String::from);
    commit_folder(out, files, &names)?;
    if !quiet {
        let (t0, t1) = (summary.initial.grad_map_total, summary.last.grad_map_total);
        println!(
            "paper-appendix-a ({}{}): {} outer iterations, {} sampled transitions, {:.3} s",
            summary.mode,
            if quick { ", quick" } else { "" },
            records.len() - 1,
            result.samples,
            result.seconds
        );
        println!(
            "  F = {:.6} (start {:.6})",
            result.objective, first.objective
        );
        println!(
            "  exact gradient-mapping norm: {t0:.4e} -> {t1:.4e} (x{:.2})",
            t0 / t1
        );
        println!(
            "  ‖G_θ‖ = {:.4e}, ‖G_ξ‖ = {:.4e}",
            result.grad_map_theta, result.grad_map_xi
        );
        println!(
            "  wrote {}/{{log.jsonl, summary.json, figure.png, figure.svg}}",
            out.display()
        );
    }
    Ok(crate::commands::exit_for(result.status))
}

/// What `summary.json` holds for `--compare`.
#[derive(serde::Serialize)]
struct CompareSummary {
    experiment: &'static str,
    quick: bool,
    version: &'static str,
    seed: u64,
    /// One row per run, in the order they ran.
    table: Vec<CompareRow>,
    /// Each run's own summary (as `rrl reproduce` writes it).
    runs: Vec<(String, rrl::preset::Summary)>,
}

/// `--compare`: exact, score, baseline and model-based on the same preset, one log each
/// (log-NAME.jsonl), one figure and one table.
pub fn compare(options: &Options, out: &Path, quiet: bool) -> Result<ExitCode> {
    let preset = options.preset()?;
    let quick = options.quick;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut runs = Vec::new();
    let mut files = output::StagedSet::default();
    let mut names = Vec::new();
    for (name, settings) in preset.compare_variants() {
        let log = out.join(format!("log-{name}.jsonl"));
        let (result, records, staged) = run_logged(&preset, settings.clone(), &log, quiet)?;
        files.push(staged);
        names.push(format!("log-{name}.jsonl"));
        let summary = preset.summary_with(&settings, &result, &records[0], quick);
        runs.push((name, result, records, summary));
    }
    let exact_final = runs[0].1.grad_map_total();
    let table: Vec<CompareRow> = runs
        .iter()
        .map(|(name, result, records, _)| CompareRow::new(name, records, result, exact_final))
        .collect();
    let summary = CompareSummary {
        experiment: "paper-appendix-a",
        quick,
        version: rrl::VERSION,
        seed: preset.settings.seed,
        table: table.clone(),
        runs: runs
            .iter()
            .map(|(n, _, _, s)| (n.to_string(), s.clone()))
            .collect(),
    };
    files.push(output::stage_text(
        &out.join("summary.json"),
        &(serde_json::to_string_pretty(&summary)? + "\n"),
    )?);
    let title = format!(
        "Algorithm 1 on the paper's preset: estimators compared{}",
        if quick { " (quick)" } else { "" }
    );
    let lines: Vec<(&str, &[IterRecord])> =
        runs.iter().map(|(n, _, r, _)| (*n, r.as_slice())).collect();
    let figures = ["png", "svg"].map(|ext| out.join(format!("figure.{ext}")));
    for f in output::stage_figures(&figures, |tmp| plot::plot_compare(&lines, &title, tmp))? {
        files.push(f);
    }
    names.extend(["summary.json", "figure.png", "figure.svg"].map(String::from));
    commit_folder(out, files, &names)?;
    if !quiet {
        println!(
            "paper-appendix-a, estimators compared (seed {}{}):",
            preset.settings.seed,
            if quick { ", quick" } else { "" }
        );
        println!(
            "  {:<12} {:>12} {:>14} {:>9} {:>12} {:>9}",
            "run", "final norm", "mean last 50", "/ exact", "transitions", "seconds"
        );
        for r in &table {
            println!(
                "  {:<12} {:>12.4e} {:>14.4e} {:>9.2} {:>12} {:>9.3}",
                r.name, r.final_norm, r.mean_last_50, r.ratio_to_exact, r.samples, r.seconds
            );
        }
        println!(
            "  wrote {}/{{log-*.jsonl, summary.json, figure.png, figure.svg}}",
            out.display()
        );
    }
    let worst = runs
        .iter()
        .map(|r| r.1.status)
        .find(|s| !matches!(s, Status::Converged | Status::Finished))
        .unwrap_or(Status::Finished);
    Ok(crate::commands::exit_for(worst))
}
