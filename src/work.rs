//! What a piece of work costs and how it is interrupted, for the pure modules: no I/O, no
//! async, only `std`.
//!
//! - [`Cost`]: the memory and arithmetic a computation will need, estimated from the shape of
//!   its input before anything is allocated. The core ([`crate::service::budget`]) checks it
//!   against the configured budgets, so an allocation failure is never reachable from a
//!   request.
//! - [`Stop`]: cooperative interruption. Long loops call [`Stop::check`] between steps and
//!   return [`Interrupted`] when a job was cancelled or a request's deadline passed.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// Estimated cost of a computation: peak memory in bytes and floating-point operations.
/// Estimates are upper bounds on memory (every large buffer alive at once) and rough counts
/// of the arithmetic of the innermost loops.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Cost {
    pub bytes: f64,
    pub flops: f64,
}

impl Cost {
    /// `count` values of `size` bytes each (computed in `f64` so that no product overflows).
    pub fn values(count: f64, size: usize) -> Cost {
        Cost {
            bytes: count * size as f64,
            flops: 0.0,
        }
    }

    pub fn flops(flops: f64) -> Cost {
        Cost { bytes: 0.0, flops }
    }

    /// Both costs at once (buffers alive together, work done one after the other).
    pub fn plus(self, other: Cost) -> Cost {
        Cost {
            bytes: self.bytes + other.bytes,
            flops: self.flops + other.flops,
        }
    }

    /// The larger memory of two phases that do not overlap, and both phases' work.
    pub fn then(self, other: Cost) -> Cost {
        Cost {
            bytes: self.bytes.max(other.bytes),
            flops: self.flops + other.flops,
        }
    }

    /// `times` of this cost alive at once.
    pub fn times(self, times: f64) -> Cost {
        Cost {
            bytes: self.bytes * times,
            flops: self.flops * times,
        }
    }
}

/// Why work stopped before it finished.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Interrupted {
    /// Cancellation was asked for (a job cancelled, its lease lost, the process stopping).
    Cancelled,
    /// The request's deadline passed.
    DeadlineExceeded,
}

/// Time a loop runs before [`Stop::check_pace`] projects its end.
pub const PACE_AFTER: std::time::Duration = std::time::Duration::from_millis(200);

/// A cheap, cloneable handle that long computations poll. Checking costs one atomic load
/// and, with a deadline, one clock read: call it between steps of a few milliseconds.
#[derive(Debug, Clone, Default)]
pub struct Stop {
    flag: Option<Arc<AtomicBool>>,
    deadline: Option<Instant>,
}

impl Stop {
    /// Never interrupts (benchmarks, the evaluation harness, tests).
    pub fn never() -> Stop {
        Stop::default()
    }

    /// Interrupts once `flag` is set or `deadline` passes.
    pub fn new(flag: Arc<AtomicBool>, deadline: Option<Instant>) -> Stop {
        Stop {
            flag: Some(flag),
            deadline,
        }
    }

    /// `Err` once the work should stop.
    pub fn check(&self) -> Result<(), Interrupted> {
        if self
            .flag
            .as_ref()
            .is_some_and(|f| f.load(Ordering::Relaxed))
        {
            return Err(Interrupted::Cancelled);
        }
        if self.deadline.is_some_and(|d| Instant::now() >= d) {
            return Err(Interrupted::DeadlineExceeded);
        }
        Ok(())
    }

    /// [`Stop::check`] inside a loop of `total` steps of about equal cost, `done` of them
    /// done since `started`: also `Err(DeadlineExceeded)` once the pace so far, extrapolated
    /// to every step, would pass the deadline. Work that cannot finish in time then gives
    /// its cores back after a small part of it, not at the deadline. The estimates made
    /// before work starts are lower bounds and admit such work; the pace is measured.
    /// No projection in the first [`PACE_AFTER`] (caches and pages warming up).
    pub fn check_pace(
        &self,
        started: Instant,
        done: usize,
        total: usize,
    ) -> Result<(), Interrupted> {
        self.check()?;
        let Some(deadline) = self.deadline else {
            return Ok(());
        };
        let elapsed = started.elapsed();
        if done == 0 || done >= total || elapsed < PACE_AFTER {
            return Ok(());
        }
        let projected = std::time::Duration::try_from_secs_f64(
            elapsed.as_secs_f64() * (total as f64 / done as f64),
        )
        .ok()
        .and_then(|p| started.checked_add(p));
        match projected {
            Some(end) if end <= deadline => Ok(()),
            _ => Err(Interrupted::DeadlineExceeded),
        }
    }

    /// True once the work should stop.
    pub fn is_set(&self) -> bool {
        self.check().is_err()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn stop_reports_why() {
        assert_eq!(Stop::never().check(), Ok(()));
        let flag = Arc::new(AtomicBool::new(false));
        let stop = Stop::new(flag.clone(), None);
        assert_eq!(stop.check(), Ok(()));
        flag.store(true, Ordering::Relaxed);
        assert_eq!(stop.check(), Err(Interrupted::Cancelled));
        let past = Stop::new(
            Arc::new(AtomicBool::new(false)),
            Some(Instant::now() - Duration::from_millis(1)),
        );
        assert_eq!(past.check(), Err(Interrupted::DeadlineExceeded));
    }

    #[test]
    fn a_pace_that_cannot_make_the_deadline_stops_early() {
        let flag = Arc::new(AtomicBool::new(false));
        let stop = Stop::new(flag, Some(Instant::now() + Duration::from_secs(2)));
        let started = Instant::now() - Duration::from_millis(600);
        // One step in 600 ms of a hundred: 60 s projected, past the deadline.
        assert_eq!(
            stop.check_pace(started, 1, 100),
            Err(Interrupted::DeadlineExceeded)
        );
        // Nearly done: about 606 ms projected.
        assert_eq!(stop.check_pace(started, 99, 100), Ok(()));
        // Too early to tell, nothing done, or absurd totals: no panic, a clear answer.
        assert_eq!(stop.check_pace(Instant::now(), 1, 100), Ok(()));
        assert_eq!(stop.check_pace(started, 0, 100), Ok(()));
        assert_eq!(
            stop.check_pace(started, 1, usize::MAX),
            Err(Interrupted::DeadlineExceeded)
        );
        // Without a deadline there is nothing to project against.
        assert_eq!(Stop::never().check_pace(started, 1, usize::MAX), Ok(()));
    }

    #[test]
    fn costs_combine() {
        let a = Cost::values(10.0, 8);
        let b = Cost::values(5.0, 8).plus(Cost::flops(3.0));
        assert_eq!(a.plus(b).bytes, 120.0);
        assert_eq!(
            a.then(b),
            Cost {
                bytes: 80.0,
                flops: 3.0
            }
        );
        assert_eq!(b.times(2.0).flops, 6.0);
    }
}
