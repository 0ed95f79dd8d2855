//! [`Duo`]: one helper thread that waits, spinning, for the second half of short jobs.
//!
//! Algorithm 1 on a small model does the same few tens of microseconds of work thousands of
//! times (project a kernel, rebuild its alias tables, draw two batches). Handing half of it to
//! the rayon pool costs more than it saves: an idle worker sleeps within microseconds and
//! takes longer than that to wake. The helper of a `Duo` spins for a while after each job
//! (then sleeps until the next), so a two-way fork-join costs well under a microsecond. It is
//! meant for one solve on two or more threads; it changes no result, since each half does
//! what it would do alone.

#![allow(unsafe_code)]

use std::any::Any;
use std::cell::UnsafeCell;
use std::panic::{self, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU8, Ordering::SeqCst};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

const IDLE: u8 = 0;
const POSTED: u8 = 1;
const DONE: u8 = 2;
const QUIT: u8 = 3;

/// How long the helper spins for the next job before it sleeps.
const SPIN: Duration = Duration::from_micros(300);

/// A job on the caller's stack, its lifetime erased (see [`Duo::join`]).
type Job = *mut (dyn FnMut() + Send + 'static);

struct Slot {
    state: AtomicU8,
    sleeping: AtomicBool,
    lock: Mutex<()>,
    wake: Condvar,
    job: UnsafeCell<Option<Job>>,
    panic: UnsafeCell<Option<Box<dyn Any + Send>>>,
}

// SAFETY: `job` is written by the caller before it stores `POSTED` and read by the helper after
// it loads `POSTED`; `panic` is written by the helper before it stores `DONE` and read by the
// caller after it loads `DONE` (all `SeqCst`). The two sides never touch them at once.
unsafe impl Sync for Slot {}
unsafe impl Send for Slot {}

/// A helper thread for two-way fork-join of short jobs (see the module's notes).
pub struct Duo {
    slot: Arc<Slot>,
    thread: Option<JoinHandle<()>>,
}

impl std::fmt::Debug for Duo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Duo")
    }
}

impl Duo {
    /// Starts the helper thread; `None` if the system refuses a thread.
    pub fn new() -> Option<Self> {
        let slot = Arc::new(Slot {
            state: AtomicU8::new(IDLE),
            sleeping: AtomicBool::new(false),
            lock: Mutex::new(()),
            wake: Condvar::new(),
            job: UnsafeCell::new(None),
            panic: UnsafeCell::new(None),
        });
        let helper = slot.clone();
        let thread = std::thread::Builder::new()
            .name("rrl-duo".into())
            .spawn(move || serve(&helper))
            .ok()?;
        Some(Duo {
            slot,
            thread: Some(thread),
        })
    }

    /// Runs `a` on this thread and `b` on the helper at the same time; returns both results
    /// once both have finished. A panic in either is resumed here, after both have finished.
    pub fn join<RA, RB: Send>(
        &mut self,
        a: impl FnOnce() -> RA,
        b: impl FnOnce() -> RB + Send,
    ) -> (RA, RB) {
        // SAFETY: the helper is idle (`&mut self`: one join at a time, each waits for `DONE`);
        // a panic an earlier caller did not collect (its own side panicked too) is dropped.
        unsafe { *self.slot.panic.get() = None };
        let mut b = Some(b);
        let mut rb = None;
        let mut job = || rb = Some((b.take().expect("the job runs once"))());
        let job: &mut (dyn FnMut() + Send + '_) = &mut job;
        // SAFETY: the helper calls the job only between the `POSTED` store below and its
        // `DONE` store, and `Wait` keeps this function from returning or unwinding before it
        // has seen `DONE`; so the job (and what it borrows) outlives every use of the pointer.
        let job: Job = unsafe { std::mem::transmute::<&mut (dyn FnMut() + Send + '_), Job>(job) };
        // SAFETY: the helper is idle (`&mut self`: one join at a time, each waits for `DONE`).
        unsafe { *self.slot.job.get() = Some(job) };
        self.slot.state.store(POSTED, SeqCst);
        if self.slot.sleeping.load(SeqCst) {
            let _held = self.slot.lock.lock().unwrap_or_else(|e| e.into_inner());
            self.slot.wake.notify_one();
        }
        let ra = {
            let _wait = Wait(&self.slot);
            a()
        };
        // SAFETY: `Wait` has seen `DONE`; the helper does not touch `panic` until the next job.
        if let Some(p) = unsafe { (*self.slot.panic.get()).take() } {
            panic::resume_unwind(p);
        }
        (ra, rb.expect("the helper ran the job"))
    }
}

/// Waits (on drop, so also while unwinding) until the helper has finished the posted job.
struct Wait<'a>(&'a Slot);

impl Drop for Wait<'_> {
    fn drop(&mut self) {
        let mut spins = 0u32;
        while self.0.state.load(SeqCst) != DONE {
            spins = spins.wrapping_add(1);
            if spins.is_multiple_of(4096) {
                std::thread::yield_now();
            } else {
                std::hint::spin_loop();
            }
        }
        self.0.state.store(IDLE, SeqCst);
    }
}

impl Drop for Duo {
    fn drop(&mut self) {
        self.slot.state.store(QUIT, SeqCst);
        {
            let _held = self.slot.lock.lock().unwrap_or_else(|e| e.into_inner());
            self.slot.wake.notify_one();
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The helper's loop: spin for a posted job, sleep after [`SPIN`] without one.
fn serve(slot: &Slot) {
    loop {
        let mut since = Instant::now();
        let mut spins = 0u32;
        loop {
            match slot.state.load(SeqCst) {
                POSTED => break,
                QUIT => return,
                _ => {}
            }
            std::hint::spin_loop();
            spins = spins.wrapping_add(1);
            if spins.is_multiple_of(1024) && since.elapsed() > SPIN {
                slot.sleeping.store(true, SeqCst);
                {
                    let mut held = slot.lock.lock().unwrap_or_else(|e| e.into_inner());
                    while !matches!(slot.state.load(SeqCst), POSTED | QUIT) {
                        held = slot.wake.wait(held).unwrap_or_else(|e| e.into_inner());
                    }
                }
                slot.sleeping.store(false, SeqCst);
                since = Instant::now();
            }
        }
        // SAFETY: `POSTED` was stored after the job was written (see `Duo::join`).
        let job = unsafe { (*slot.job.get()).take() }.expect("a posted job");
        // SAFETY: the caller keeps the job alive until it sees `DONE` (see `Duo::join`).
        let outcome = panic::catch_unwind(AssertUnwindSafe(|| unsafe { (*job)() }));
        if let Err(p) = outcome {
            // SAFETY: the caller reads `panic` only after it sees `DONE`.
            unsafe { *slot.panic.get() = Some(p) };
        }
        slot.state.store(DONE, SeqCst);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Both halves run, on two threads, with borrowed data; many joins in a row (some after
    /// the helper has gone to sleep); a panic on either side comes back to the caller.
    #[test]
    fn joins_run_both_halves_and_return_panics() {
        let mut duo = Duo::new().expect("a thread");
        let data: Vec<u64> = (0..1000).collect();
        let (lo, hi) = data.split_at(500);
        for round in 0..2000u64 {
            let (a, (b, tb)) = duo.join(
                || lo.iter().sum::<u64>() + round,
                || (hi.iter().sum::<u64>(), std::thread::current().id()),
            );
            assert_eq!((a, b), (124750 + round, 374750));
            assert_ne!(tb, std::thread::current().id(), "b ran on the helper");
            if round % 500 == 0 {
                std::thread::sleep(Duration::from_millis(2));
            }
        }
        let mut out = [0u8; 2];
        let (left, right) = out.split_at_mut(1);
        duo.join(|| left[0] = 1, || right[0] = 2);
        assert_eq!(out, [1, 2]);
        let caught = panic::catch_unwind(AssertUnwindSafe(|| {
            duo.join(|| 1, || -> u8 { panic!("helper side") })
        }));
        assert!(caught.is_err());
        let caught = panic::catch_unwind(AssertUnwindSafe(|| {
            duo.join(|| -> u8 { panic!("caller side") }, || 2)
        }));
        assert!(caught.is_err());
        assert_eq!(duo.join(|| 3, || 4), (3, 4), "usable after panics");
    }
}
