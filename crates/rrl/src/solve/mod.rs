//! The driver loop and the solvers (SPEC §7).
//!
//! Every iterative solver implements [`Solver`]; [`run`] owns iteration counting, the time
//! limit and the observers (progress bars, logs), so algorithms hold no I/O.

pub mod algorithm1;
pub mod algorithm2;
pub mod feasible;
pub mod robust_dp;

use std::time::Instant;

pub use algorithm1::{Algorithm1, Algorithm1Result, Algorithm1Settings};
pub use robust_dp::{DpMethod, DpResult, DpSettings, RobustDp};

/// How a solve ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Status {
    /// Reached its convergence criterion.
    Converged,
    /// Ran every iteration it was asked for (no convergence criterion, e.g. Algorithm 1).
    Finished,
    /// Hit its iteration limit before its convergence criterion.
    MaxIterations,
    /// A local method could make no further progress before meeting its criterion.
    Stalled,
    /// Hit the time limit ([`Limits::max_seconds`]).
    TimeLimit,
    /// Asked to stop ([`Limits::cancel`]); the result is the last iterate.
    Interrupted,
    /// An iterate's record was not finite (NaN or ±∞).
    NumericalError,
    /// A step failed numerically (a linear solve, a conic solve, a utility outside its domain
    /// where the solver could not step around it); the result is the last good iterate and
    /// the message says what happened.
    Failed,
    /// The problem has no (strictly) feasible point; the message gives the best value found.
    Infeasible,
}

/// One record per outer iteration: what observers see.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct IterRecord {
    /// Phase of a multi-phase method (Algorithm 1: 1 or 2).
    pub phase: u32,
    /// Outer iteration within the phase (0 = the starting point of the phase).
    pub iteration: usize,
    /// `F(θ, ξ)` at the iterate, exact.
    pub objective: f64,
    /// `‖G_θ‖`, exact (0 for solvers without a gradient mapping: dynamic programming).
    pub grad_map_theta: f64,
    /// `‖G_ξ‖`, exact (0 for solvers without a gradient mapping).
    pub grad_map_xi: f64,
    /// Bellman residual `‖T v − v‖∞` (dynamic programming only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub residual: Option<f64>,
    /// Sampled transitions so far.
    pub samples: u64,
    /// Seconds since the solve started.
    pub seconds: f64,
}

impl IterRecord {
    /// `‖(G_θ, G_ξ)‖`, the paper's stationarity measure.
    pub fn grad_map_total(&self) -> f64 {
        self.grad_map_theta.hypot(self.grad_map_xi)
    }
}

/// Receives every record as the solve runs.
pub trait Observer {
    /// Called with each record observers are to see.
    fn observe(&mut self, record: &IterRecord);
    /// Called once before the first record with the total number of records expected.
    fn start(&mut self, _total: usize) {}
    /// Called once after the last record.
    fn finish(&mut self) {}
}

/// A solver error.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SolveError {
    #[error(transparent)]
    /// An exact evaluation failed.
    Eval(#[from] crate::eval::EvalError),
    #[error(transparent)]
    /// The utility is undefined at an iterate.
    Utility(#[from] crate::utility::UtilityError),
    #[error("invalid setting {field} = {value}: {reason}")]
    /// Invalid setting `field` = `value`: `reason`.
    Setting {
        /// The field.
        field: &'static str,
        /// The value given.
        value: String,
        /// Why.
        reason: &'static str,
    },
}

/// An iterative solver driven by [`run`].
pub trait Solver {
    /// What the solve returns.
    type Output;
    /// Prepares the first iterate and returns its record.
    fn init(&mut self, clock: &Instant) -> Result<IterRecord, SolveError>;
    /// Runs one outer iteration and returns its record.
    fn next_iter(&mut self, clock: &Instant) -> Result<IterRecord, SolveError>;
    /// Runs one outer iteration; with `record` false nobody will read its record, and a
    /// solver whose records cost real work (exact metrics beside a sampled method) may skip
    /// it and return `None`. By default, [`Self::next_iter`].
    fn step(&mut self, clock: &Instant, record: bool) -> Result<Option<IterRecord>, SolveError> {
        let _ = record;
        self.next_iter(clock).map(Some)
    }
    /// The record of the current iterate, after a [`Self::step`] that skipped it (the loop
    /// asks for it when the solve ends there). By default none.
    fn record_now(&mut self, _clock: &Instant) -> Result<Option<IterRecord>, SolveError> {
        Ok(None)
    }
    /// Transitions sampled so far (0 for exact methods); the loop stamps it, with the time,
    /// on every record.
    fn samples(&self) -> u64 {
        0
    }
    /// `Some(status)` when the solver should stop.
    fn terminate(&self) -> Option<Status>;
    /// Records the solve will produce at most (for progress bars).
    fn planned_records(&self) -> usize;
    /// Builds the output once the loop ends.
    fn finish(self, status: Status, seconds: f64) -> Self::Output;
    /// Told why an iteration failed (the loop then ends with [`Status::Failed`] and the last
    /// good iterate); solvers keep the message for their output.
    fn fail(&mut self, _error: &SolveError) {}
}

/// Limits the driver enforces, and how often observers see a record.
#[derive(Clone, Debug, Default)]
pub struct Limits {
    /// Stop after this many seconds (status `time-limit`).
    pub max_seconds: Option<f64>,
    /// Stop at the next iteration once this flag is set (status `interrupted`): another
    /// thread (a Ctrl-C handler, a GUI) asks the solve to end.
    pub cancel: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>,
    /// Observers see the start, every `log_every`-th iteration and the last (`None`: every
    /// iteration; `Some(0)`: the start and the last only). Records nobody reads are not
    /// computed where a solver can skip them (Algorithm 1's exact metrics).
    pub log_every: Option<usize>,
}

impl Limits {
    /// Whether observers see the record of iteration `n` (1-based).
    fn wants(&self, n: usize) -> bool {
        match self.log_every.unwrap_or(1) {
            0 => false,
            every => n.is_multiple_of(every),
        }
    }

    /// Records observers see when a solve runs `planned` records' worth of iterations.
    fn thinned(&self, planned: usize) -> usize {
        let n = planned.saturating_sub(1);
        match self.log_every.unwrap_or(1) {
            0 => 1 + usize::from(n > 0),
            every => 1 + n / every + usize::from(!n.is_multiple_of(every)),
        }
    }
}

/// Whether a record is finite (NaN or ±∞ end the loop with [`Status::NumericalError`]).
fn finite(rec: &IterRecord) -> bool {
    rec.objective.is_finite()
        && rec.grad_map_theta.is_finite()
        && rec.grad_map_xi.is_finite()
        && rec.residual.is_none_or(f64::is_finite)
}

/// The one driver loop for every iterative solver. An error while preparing the first iterate
/// is returned; one in a later iteration ends the loop with [`Status::Failed`] (the solver is
/// told why, through [`Solver::fail`]). Observers see the records [`Limits::log_every`] asks
/// for, and always the first and the last; without observers (and no `log_every` set) only
/// those two are made.
pub fn run<S: Solver>(
    mut solver: S,
    observers: &mut [&mut dyn Observer],
    limits: Limits,
) -> Result<S::Output, SolveError> {
    let clock = Instant::now();
    let limits = match limits.log_every {
        None if observers.is_empty() => Limits {
            log_every: Some(0),
            ..limits
        },
        _ => limits,
    };
    for o in observers.iter_mut() {
        o.start(limits.thinned(solver.planned_records()));
    }
    // Time and samples come from the loop, the same way for every solver.
    let stamp = |rec: &mut IterRecord, samples: u64| {
        rec.seconds = clock.elapsed().as_secs_f64();
        rec.samples = samples;
    };
    let mut first = solver.init(&clock)?;
    stamp(&mut first, solver.samples());
    for o in observers.iter_mut() {
        o.observe(&first);
    }
    // The last iteration's record when observers have not seen it, and whether one was made.
    let mut unseen: Option<IterRecord> = None;
    let mut skipped = false;
    let mut n = 0;
    let status = loop {
        if let Some(status) = solver.terminate() {
            break status;
        }
        if limits
            .max_seconds
            .is_some_and(|m| clock.elapsed().as_secs_f64() > m)
        {
            break Status::TimeLimit;
        }
        if limits
            .cancel
            .as_ref()
            .is_some_and(|c| c.load(std::sync::atomic::Ordering::Relaxed))
        {
            break Status::Interrupted;
        }
        n += 1;
        let want = limits.wants(n);
        let rec = match solver.step(&clock, want) {
            Ok(rec) => rec,
            Err(e) => {
                solver.fail(&e);
                break Status::Failed;
            }
        };
        (unseen, skipped) = (None, rec.is_none());
        let Some(mut rec) = rec else { continue };
        stamp(&mut rec, solver.samples());
        let bad = !finite(&rec);
        if want || bad {
            for o in observers.iter_mut() {
                o.observe(&rec);
            }
        } else {
            unseen = Some(rec);
        }
        if bad {
            break Status::NumericalError;
        }
    };
    // The last iterate's record, if observers have not seen it.
    let last = match (unseen, skipped) {
        (Some(rec), _) => Some(rec),
        (None, true) => solver.record_now(&clock).ok().flatten().map(|mut rec| {
            stamp(&mut rec, solver.samples());
            rec
        }),
        (None, false) => None,
    };
    let mut status = status;
    if let Some(rec) = last {
        for o in observers.iter_mut() {
            o.observe(&rec);
        }
        if !finite(&rec) && matches!(status, Status::Converged | Status::Finished) {
            status = Status::NumericalError;
        }
    }
    for o in observers.iter_mut() {
        o.finish();
    }
    Ok(solver.finish(status, clock.elapsed().as_secs_f64()))
}

/// An observer that keeps every record (for tests and summaries).
#[derive(Default, Debug)]
pub struct History(pub Vec<IterRecord>);

impl Observer for History {
    fn observe(&mut self, record: &IterRecord) {
        self.0.push(record.clone());
    }
}

/// Writes one JSON object per record, one per line.
pub struct JsonlLog<W: std::io::Write> {
    out: W,
    /// The first write error, if any (the log stops writing).
    pub error: Option<std::io::Error>,
}

impl<W: std::io::Write> JsonlLog<W> {
    /// A log writing to `out`.
    pub fn new(out: W) -> Self {
        JsonlLog { out, error: None }
    }
    /// The writer.
    pub fn into_inner(self) -> W {
        self.out
    }
}

impl<W: std::io::Write> Observer for JsonlLog<W> {
    fn observe(&mut self, record: &IterRecord) {
        if self.error.is_some() {
            return;
        }
        let line = serde_json::to_string(record).expect("records serialize");
        if let Err(e) = writeln!(self.out, "{line}") {
            self.error = Some(e);
        }
    }
    fn finish(&mut self) {
        if let Err(e) = self.out.flush() {
            self.error.get_or_insert(e);
        }
    }
}
