//! `rrl bench --scale`: every command, whole process, on seeded Garnet models of growing size.
//!
//! Each case runs this binary as a child process on a generated problem file, so its time and
//! peak memory (the child's maximum resident set, from `wait4`) are what a user sees. A case
//! that runs past the time limit is killed, and the command's larger sizes are skipped.

use std::fmt::Write as _;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use plotters::prelude::*;

use crate::output;

/// What one case measured.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Measured {
    pub case: &'static str,
    pub states: usize,
    /// `ok` (exit 0 or 1: a result was written), `timeout`, `skipped` or `error (exit N)`.
    pub outcome: String,
    pub seconds: Option<f64>,
    pub peak_mib: Option<f64>,
}

/// Runs every case at every size (Garnet, 4 actions, 10 next states, γ = 0.99, seed 1).
pub fn run(
    sizes: &[usize],
    limit: f64,
    out: &Path,
    threads: usize,
    quiet: bool,
) -> Result<Vec<Measured>> {
    let say = |line: String| {
        if !quiet {
            println!("{line}");
        }
    };
    let exe = std::env::current_exe().context("finding the rrl binary")?;
    let work = tempfile::Builder::new()
        .prefix("rrl-bench-scale-")
        .tempdir()
        .context("creating a scratch folder")?;
    let mut results = Vec::new();
    say(format!(
        "rrl {} bench --scale: Garnet S x 4 actions x 10 next states, gamma 0.99; whole process, {threads} thread(s), limit {limit} s per case",
        rrl::VERSION
    ));
    let cases = rrl::bench::scale_cases();
    for case in &cases {
        let (name, command) = (case.name, case.command.name());
        let mut over = false;
        for &ns in sizes {
            if over {
                results.push(Measured {
                    case: name,
                    states: ns,
                    outcome: "skipped".into(),
                    seconds: None,
                    peak_mib: None,
                });
                continue;
            }
            let problem = work.path().join(format!("garnet-{ns}.toml"));
            let text = rrl::io::problem::to_toml(&case.spec(ns));
            std::fs::write(&problem, text).context("writing a bench problem")?;
            let mut args: Vec<String> = vec![
                "--quiet".into(),
                "--threads".into(),
                threads.to_string(),
                command.to_string(),
            ];
            if command != "solve" {
                let policy = work.path().join(format!("uniform-{ns}.json"));
                if !policy.exists() {
                    let mut json = String::from("{\"policy\": [");
                    for s in 0..ns {
                        json.push_str(if s == 0 { "" } else { "," });
                        json.push_str("[0.25,0.25,0.25,0.25]");
                    }
                    json.push_str("]}\n");
                    std::fs::write(&policy, json).context("writing a bench policy")?;
                }
                args.push("--policy".into());
                args.push(policy.display().to_string());
            }
            args.push(problem.display().to_string());
            args.push("--out".into());
            args.push(work.path().join("result.json").display().to_string());
            let m = measure(&exe, &args, limit)?;
            let row = Measured {
                case: name,
                states: ns,
                outcome: m.0,
                seconds: m.1,
                peak_mib: m.2,
            };
            over = row.outcome != "ok";
            say(format!(
                "  {name:<50} S = {ns:>7}  {:>10}  {:>10}  {}",
                match (row.seconds, row.outcome.as_str()) {
                    (Some(t), _) => format!("{t:.3} s"),
                    (None, "timeout") => format!("> {limit} s"),
                    _ => "-".into(),
                },
                row.peak_mib.map_or("-".into(), |m| format!("{m:.0} MiB")),
                if row.outcome == "ok" {
                    ""
                } else {
                    &row.outcome
                }
            ));
            results.push(row);
        }
        let fit = exponent(&results, name);
        if let Some(e) = fit {
            say(format!("  {name:<50} time grows like S^{e:.2}"));
        }
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    output::write_text(&out.join("scale.md"), &table(&results, sizes))?;
    output::write_text(
        &out.join("scale.json"),
        &(serde_json::to_string_pretty(&results)? + "\n"),
    )?;
    for ext in ["png", "svg"] {
        let path = out.join(format!("scale.{ext}"));
        output::write_figure(&path, |p| plot(&results, p))?;
    }
    say(format!(
        "  wrote {}/scale.md, scale.json, scale.png, scale.svg",
        out.display()
    ));
    Ok(results)
}

/// Runs `exe args` with a time limit: (outcome, seconds, peak MiB).
#[cfg(unix)]
// The child is reaped by `wait4` (which also gives its peak memory), not `Child::wait`.
#[allow(clippy::zombie_processes)]
fn measure(exe: &Path, args: &[String], limit: f64) -> Result<(String, Option<f64>, Option<f64>)> {
    let child = Command::new(exe)
        .args(args)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .context("starting a bench case")?;
    let pid = child.id() as libc::pid_t;
    let start = Instant::now();
    let mut status = 0;
    // SAFETY: rusage is plain data; wait4 only writes into it and `status`.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    let mut timed_out = false;
    loop {
        let r = unsafe { libc::wait4(pid, &mut status, libc::WNOHANG, &mut usage) };
        if r == pid {
            break;
        }
        if r < 0 {
            anyhow::bail!(
                "waiting for a bench case: {}",
                std::io::Error::last_os_error()
            );
        }
        if !timed_out && start.elapsed().as_secs_f64() > limit {
            timed_out = true;
            unsafe { libc::kill(pid, libc::SIGKILL) };
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let seconds = start.elapsed().as_secs_f64();
    // ru_maxrss is in KiB on Linux.
    let peak = usage.ru_maxrss as f64 / 1024.0;
    if timed_out {
        return Ok(("timeout".into(), None, Some(peak)));
    }
    let code = if libc::WIFEXITED(status) {
        libc::WEXITSTATUS(status)
    } else {
        -1
    };
    Ok(match code {
        0 | 1 => ("ok".into(), Some(seconds), Some(peak)),
        c => (format!("error (exit {c})"), None, Some(peak)),
    })
}

#[cfg(not(unix))]
fn measure(exe: &Path, args: &[String], _limit: f64) -> Result<(String, Option<f64>, Option<f64>)> {
    let start = Instant::now();
    let status = Command::new(exe).args(args).status()?;
    let seconds = start.elapsed().as_secs_f64();
    Ok(match status.code() {
        Some(0 | 1) => ("ok".into(), Some(seconds), None),
        c => (format!("error (exit {c:?})"), None, None),
    })
}

/// Least-squares slope of log(time) against log(S) over a case's finished sizes.
fn exponent(results: &[Measured], case: &str) -> Option<f64> {
    let pts: Vec<(f64, f64)> = results
        .iter()
        .filter(|m| m.case == case)
        .filter_map(|m| {
            m.seconds
                .map(|t| ((m.states as f64).ln(), t.max(1e-4).ln()))
        })
        .collect();
    if pts.len() < 2 {
        return None;
    }
    let n = pts.len() as f64;
    let (mx, my) = (
        pts.iter().map(|p| p.0).sum::<f64>() / n,
        pts.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
    (sxx > 0.0).then(|| sxy / sxx)
}

/// The Markdown table of the README.
fn table(results: &[Measured], sizes: &[usize]) -> String {
    let mut t = String::from("| command |");
    for s in sizes {
        let _ = write!(t, " S = {s} |");
    }
    t.push_str(" growth |\n|---|");
    for _ in sizes {
        t.push_str("---|");
    }
    t.push_str("---|\n");
    for name in rrl::bench::scale_cases().iter().map(|c| c.name) {
        let _ = write!(t, "| {name} |");
        for &s in sizes {
            let cell = results
                .iter()
                .find(|m| m.case == name && m.states == s)
                .map_or("-".to_string(), |m| match (m.outcome.as_str(), m.seconds) {
                    ("ok", Some(sec)) => {
                        format!("{sec:.2} s, {:.0} MiB", m.peak_mib.unwrap_or(f64::NAN))
                    }
                    ("timeout", _) => "> limit".into(),
                    (o, _) => o.to_string(),
                });
            let _ = write!(t, " {cell} |");
        }
        let e = exponent(results, name).map_or("-".into(), |e| format!("S^{e:.2}"));
        let _ = writeln!(t, " {e} |");
    }
    t
}

/// Time against S, log-log, one line per command.
fn plot(results: &[Measured], path: &Path) -> Result<()> {
    crate::plot::register_font();
    crate::plot::on_backend!(path, |root| draw(root, results))
}

fn draw<DB: DrawingBackend>(
    root: DrawingArea<DB, plotters::coord::Shift>,
    results: &[Measured],
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let err = |e: &dyn std::fmt::Debug| anyhow::anyhow!("{e:?}");
    let done: Vec<&Measured> = results.iter().filter(|m| m.seconds.is_some()).collect();
    let (smin, smax) = done.iter().fold((f64::INFINITY, 0.0f64), |(a, b), m| {
        (a.min(m.states as f64), b.max(m.states as f64))
    });
    let (tmin, tmax) = done.iter().fold((f64::INFINITY, 0.0f64), |(a, b), m| {
        let t = m.seconds.unwrap_or(1.0).max(1e-3);
        (a.min(t), b.max(t))
    });
    if done.is_empty() {
        anyhow::bail!("nothing to plot: no case finished");
    }
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            "rrl: whole-process time against model size",
            ("sans-serif", 22),
        )
        .margin(16)
        .x_label_area_size(48)
        .y_label_area_size(72)
        .build_cartesian_2d(
            (smin / 1.5..smax * 1.5).log_scale(),
            (tmin / 1.5..tmax * 1.5).log_scale(),
        )
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_desc("states S (4 actions, 10 next states)")
        .y_desc("seconds")
        .x_label_formatter(&|x| format!("{x:.0}"))
        .label_style(("sans-serif", 15))
        .draw()
        .map_err(|e| err(&e))?;
    for (name, c) in rrl::bench::scale_cases()
        .iter()
        .map(|c| c.name)
        .zip(crate::plot::PALETTE)
    {
        let pts: Vec<(f64, f64)> = done
            .iter()
            .filter(|m| m.case == name)
            .map(|m| (m.states as f64, m.seconds.unwrap_or(1.0).max(1e-3)))
            .collect();
        if pts.is_empty() {
            continue;
        }
        chart
            .draw_series(LineSeries::new(pts.clone(), c.stroke_width(2)))
            .map_err(|e| err(&e))?
            .label(name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
        chart
            .draw_series(pts.into_iter().map(|p| Circle::new(p, 4, c.filled())))
            .map_err(|e| err(&e))?;
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 15))
        .draw()
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}
