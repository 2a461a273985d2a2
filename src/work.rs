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
