//! The `rrl` command line: parses, calls the library, prints, plots and shows progress.

mod commands;
mod output;
mod plot;
mod progress;
mod reproduce;
mod scale;

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "rrl",
    version,
    about = "Robust reinforcement learning with general utility"
)]
struct Cli {
    /// Print nothing but errors; no progress bar.
    #[arg(long, global = true)]
    quiet: bool,
    /// Worker threads (default: all cores). Results do not depend on it.
    #[arg(long, global = true)]
    threads: Option<usize>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Solve a problem file (TOML): robust DP for a linear utility (default ppi), Algorithm 1
    /// for any utility. Prints a summary; writes the result JSON with --out.
    Solve {
        /// The problem file (see docs/problem-format.md).
        problem: PathBuf,
        /// Result JSON to write (see docs/result-format.md); `-` writes it to stdout.
        #[arg(short, long)]
        out: Option<PathBuf>,
        /// The algorithm (default: [solver] algorithm, else by the utility). Another
        /// algorithm than the file's runs with its default settings.
        #[arg(long, value_enum)]
        algorithm: Option<rrl::problem::AlgorithmName>,
        /// Seed (overrides [solver] seed).
        #[arg(long)]
        seed: Option<u64>,
        /// Also write the per-iteration log (JSONL, plottable with `rrl plot`).
        #[arg(long)]
        log: Option<PathBuf>,
        /// Certify the solution: add a lower bound and the gap (conic programs, SPEC §9).
        #[arg(long)]
        certify: bool,
        /// Write the kernel as a dense p[s][a][s'] array instead of the sparse form (refused
        /// above 5e7 entries).
        #[arg(long)]
        dense_kernel: bool,
    },
    /// Certify a given policy on a problem: its worst case (upper bound), the best lower bound
    /// over several kernels (conic programs with clarabel) and the gap.
    Certify {
        /// The problem file.
        problem: PathBuf,
        /// Any JSON with a "policy" field shaped [s][a] (e.g. a result of `rrl solve`).
        #[arg(long)]
        policy: PathBuf,
        /// Result JSON to write; `-` writes it to stdout.
        #[arg(short, long)]
        out: Option<PathBuf>,
        /// Write the kernel as a dense p[s][a][s'] array instead of the sparse form (refused
        /// above 5e7 entries).
        #[arg(long)]
        dense_kernel: bool,
    },
    /// Robust evaluation of a given policy on a problem: its worst case, worst kernel and
    /// occupancy (exact for a linear utility, successive linearization otherwise).
    Evaluate {
        /// The problem file.
        problem: PathBuf,
        /// Any JSON with a "policy" field shaped [s][a] (e.g. a result of `rrl solve`).
        #[arg(long)]
        policy: PathBuf,
        /// Result JSON to write; `-` writes it to stdout.
        #[arg(short, long)]
        out: Option<PathBuf>,
        /// Write the kernel as a dense p[s][a][s'] array instead of the sparse form (refused
        /// above 5e7 entries).
        #[arg(long)]
        dense_kernel: bool,
    },
    /// Convert a model between CRAAM CSV (.csv), JSON (.json) and NumPy (a folder with P.npy
    /// and c.npy or r.npy); the input may also be a problem file (its [mdp]).
    Convert {
        /// Input model (.csv, .json, folder of .npy, or .toml problem).
        input: PathBuf,
        /// Output (.csv, .json, or a folder with --to npy).
        output: PathBuf,
        /// Output format (default: from the output's extension).
        #[arg(long, value_enum)]
        to: Option<commands::Format>,
        /// Discount factor for formats that do not carry one (CRAAM, NumPy).
        #[arg(long)]
        gamma: Option<f64>,
    },
    /// Time the built-in benchmark cases on this machine (seeded Garnet instances, the preset).
    Bench {
        /// Smaller instances, one run each.
        #[arg(long)]
        quick: bool,
        /// Scaling study instead: every command (solve, evaluate, certify, Algorithm 1,
        /// Algorithm 2) as a child process on Garnet S x 4 x 10 for each size; time, peak memory,
        /// the fitted growth exponent, scale.md/.json and a log-log plot scale.png/.svg.
        #[arg(long)]
        scale: bool,
        /// Sizes for --scale.
        #[arg(long, value_delimiter = ',', default_value = "100,1000,10000,100000")]
        sizes: Vec<usize>,
        /// Seconds a --scale case may run before it is killed (larger sizes are then skipped).
        #[arg(long, default_value_t = 120.0)]
        limit: f64,
        /// Output folder for --scale.
        #[arg(long, default_value = "results/bench-scale")]
        out: PathBuf,
    },
    /// Run the paper's Appendix-A experiment (Algorithm 1 on the built-in preset) and write
    /// log.jsonl, summary.json and figure.png/.svg.
    Reproduce {
        #[command(flatten)]
        options: reproduce::Options,
        /// Run exact, score, baseline and model-based (EMA 0.2) one after the other and draw
        /// them in one figure, with a table in summary.json and on stdout.
        #[arg(long, conflicts_with_all = ["exact", "estimator", "ema"])]
        compare: bool,
        /// Output folder.
        #[arg(long, default_value = "results/paper-appendix-a")]
        out: PathBuf,
    },
    /// Panics on purpose (tests the guard that turns a panic into exit 3).
    #[command(name = "__panic", hide = true)]
    Panic,
    /// Print a shell completion script (e.g. `rrl completions bash > ~/.local/share/bash-completion/completions/rrl`).
    Completions {
        /// The shell.
        #[arg(value_enum)]
        shell: clap_complete::Shell,
    },
    /// Plot a JSONL solver log: gradient-mapping norms against samples (PNG or SVG).
    Plot {
        /// The log.jsonl written by a solve.
        log: PathBuf,
        /// Output figure, .png or .svg.
        #[arg(short, long)]
        output: PathBuf,
        /// Figure title.
        #[arg(long, default_value = "rrl")]
        title: String,
    },
}

/// Large buffers (a kernel-length array is 32 MB at 100,000 states, a state-length one
/// 800 kB) go straight to the system and back when freed. glibc otherwise raises its mmap
/// threshold to the size of the largest block freed (up to 32 MiB), after which such buffers
/// come from the heap and their pages stay resident after use: the peak memory a user sees
/// grows by whatever was freed. At 256 KiB, state-length buffers from 32,768 states up
/// (GMRES's Krylov vectors among them) are mapped too: `solve --certify` at 100,000 states
/// peaked at 186 MB with 1 MiB, 157 MB with 256 KiB, in the same time. (Algorithm 1's
/// estimators keep their kernel-length accumulators between calls, so they are not mapped and
/// faulted in again every call.)
/// A fixed mmap threshold also fixes the trim threshold at 128 KiB, so a solver step that
/// frees and reallocates a few hundred kilobytes (Algorithm 1 at 1,000 states: 450,000 page
/// faults, 8% of its time) hands them to the system and faults them back in every time; the
/// heap keeps up to 16 MiB of free memory instead (peak memory within 2 MB of before).
fn keep_large_buffers_out_of_the_heap() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes tuning parameters of the allocator, before any thread
    // starts.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 256 << 10);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 16 << 20);
    }
}

/// Any panic is a bug: the user gets one line naming it and where it happened, asking for a
/// report, and exit code 3 — never a backtrace dump (unless RUST_BACKTRACE asks for one).
fn install_panic_guard() {
    std::panic::set_hook(Box::new(|info| {
        static ONCE: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
        if ONCE.swap(true, std::sync::atomic::Ordering::SeqCst) {
            return;
        }
        let message = info
            .payload()
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| info.payload().downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "(no message)".into());
        let at = info
            .location()
            .map(|l| format!(" at {}:{}:{}", l.file(), l.line(), l.column()))
            .unwrap_or_default();
        eprintln!(
            "error: internal error in rrl {}, please report it with the command and its input: {message}{at}",
            rrl::VERSION
        );
        if std::env::var_os("RUST_BACKTRACE").is_some_and(|v| v != "0") {
            eprintln!("{}", std::backtrace::Backtrace::force_capture());
        }
    }));
}

fn main() -> ExitCode {
    keep_large_buffers_out_of_the_heap();
    output::handle_interrupts();
    install_panic_guard();
    let cli = Cli::parse();
    let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| real_main(cli)));
    let Ok(outcome) = outcome else {
        output::remove_staged();
        return ExitCode::from(3);
    };
    match outcome {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(error_code(&e))
        }
    }
}

/// SPEC §1: 2 for bad input; 3 for an I/O or internal error (a file that cannot be written, a
/// linear solve that failed outside any solver's iterations).
fn error_code(e: &anyhow::Error) -> u8 {
    use rrl::eval::EvalError;
    use rrl::problem::RunError;
    use rrl::solve::SolveError;
    for cause in e.chain() {
        if cause.downcast_ref::<std::io::Error>().is_some() {
            return 3;
        }
        if let Some(
            RunError::Eval(EvalError::Linear(_))
            | RunError::Solve(SolveError::Eval(EvalError::Linear(_))),
        ) = cause.downcast_ref::<RunError>()
        {
            return 3;
        }
    }
    2
}

fn real_main(cli: Cli) -> Result<ExitCode> {
    let mut pool = rayon::ThreadPoolBuilder::new();
    if let Some(n) = cli.threads {
        anyhow::ensure!(n >= 1, "--threads must be at least 1, got {n}");
        pool = pool.num_threads(n);
    }
    let pool = pool.build().context("starting the thread pool")?;
    let quiet = cli.quiet;
    match cli.command {
        Command::Reproduce {
            options,
            compare,
            out,
        } => pool.install(|| {
            if compare {
                reproduce::compare(&options, &out, quiet)
            } else {
                reproduce::single(&options, &out, quiet)
            }
        }),
        Command::Solve {
            problem,
            out,
            algorithm,
            seed,
            log,
            certify,
            dense_kernel,
        } => pool.install(|| {
            commands::solve(
                &problem,
                out.as_deref(),
                algorithm,
                seed,
                log.as_deref(),
                (certify, dense_kernel),
                quiet,
            )
        }),
        ref c @ (Command::Certify {
            ref problem,
            ref policy,
            ref out,
            dense_kernel,
        }
        | Command::Evaluate {
            ref problem,
            ref policy,
            ref out,
            dense_kernel,
        }) => {
            let certify = matches!(c, Command::Certify { .. });
            pool.install(|| {
                commands::policy_command(
                    problem,
                    policy,
                    out.as_deref(),
                    (certify, dense_kernel),
                    quiet,
                )
            })
        }
        Command::Convert {
            input,
            output,
            to,
            gamma,
        } => commands::convert(&input, &output, to, gamma, quiet),
        Command::Bench {
            scale: true,
            sizes,
            limit,
            out,
            ..
        } => scale::run(&sizes, limit, &out, pool.current_num_threads(), quiet)
            .map(|_| ExitCode::SUCCESS),
        Command::Bench { quick, .. } => pool.install(|| commands::bench(quick, quiet)),
        Command::Panic => panic!("rrl __panic was asked to panic"),
        Command::Completions { shell } => {
            use clap::CommandFactory;
            clap_complete::generate(shell, &mut Cli::command(), "rrl", &mut std::io::stdout());
            Ok(ExitCode::SUCCESS)
        }
        Command::Plot { log, output, title } => {
            let records = plot::read_log(&log)?;
            output::write_figure(&output, |p| plot::plot_records(&records, &title, p))?;
            if !quiet {
                println!("wrote {}", output.display());
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}
