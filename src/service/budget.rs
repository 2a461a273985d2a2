//! The resource model: every request's cost is estimated from its shape before the work
//! starts ([`crate::work::Cost`], computed by the pure modules that know their buffers) and
//! checked here against the configured budgets, for HTTP, gRPC and jobs alike.
//!
//! - Memory: one request may use at most `max_request_memory` bytes (`--max-request-memory`,
//!   by default a quarter of the machine's memory: two compute slots at a time leave half of
//!   it to the process, the page cache and the other requests). Over it, the request is
//!   refused with [`UrsaError::ResourceExhausted`] (413 / RESOURCE_EXHAUSTED) saying what
//!   would fit, before anything is allocated.
//! - Time: a synchronous request has a deadline (`--request-deadline`, or a gRPC client's own
//!   deadline when shorter). Work whose least arithmetic cannot fit it even at an optimistic
//!   rate is refused at once; other work checks the deadline inside its loops and stops with
//!   [`UrsaError::DeadlineExceeded`]. Jobs have no deadline (they are cancelled instead).

use std::time::{Duration, Instant};

use super::UrsaError;
use crate::work::Cost;

/// What a client can do about a deadline.
pub const DEADLINE_HINT: &str =
    "submit it as a background job (POST /v1/jobs, gRPC JobService.CreateJob), which has none";

/// Optimistic arithmetic rate of one core, flop/s: work estimated to need more than the
/// deadline even at this rate on every core is refused before it starts.
const OPTIMISTIC_FLOPS_PER_CORE: f64 = 50e9;

/// Work estimated to take longer than this at the optimistic rate is heavy: it may not
/// hold every compute slot at once.
pub const HEAVY_SECONDS: f64 = 0.2;

/// Seconds `cost` takes at [`OPTIMISTIC_FLOPS_PER_CORE`] on every core: a lower bound.
pub fn optimistic_seconds(cost: Cost) -> f64 {
    cost.flops / (OPTIMISTIC_FLOPS_PER_CORE * rayon::current_num_threads().max(1) as f64)
}

/// The budgets of one request.
#[derive(Debug, Clone, Copy)]
pub struct Budget {
    /// Peak memory of one request's computation, bytes.
    pub max_request_memory: u64,
    /// Deadline of a synchronous request that names none shorter.
    pub request_deadline: Duration,
    /// How long a synchronous request refused for the budget (over the memory or time
    /// budget, or stopped at the deadline) waits before its answer ([`Budget::penalise`]).
    pub refusal_delay: Duration,
}

impl Default for Budget {
    fn default() -> Self {
        Budget {
            max_request_memory: default_request_memory(),
            request_deadline: Duration::from_secs(30),
            refusal_delay: DEFAULT_REFUSAL_DELAY,
        }
    }
}

/// The thread pool of heavy work: as many threads as the global pool, each at nice 10. On
/// two cores, a 30-second K-means on the global pool took both cores from the small requests
/// beside it (their p99 went up fourfold); at nice 10 the scheduler gives a runnable thread
/// of normal priority about nine tenths of a core it shares with one of these, and the heavy
/// work still has every idle cycle.
pub fn background_pool() -> &'static rayon::ThreadPool {
    static POOL: std::sync::OnceLock<rayon::ThreadPool> = std::sync::OnceLock::new();
    POOL.get_or_init(|| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(rayon::current_num_threads())
            .thread_name(|i| format!("ursa-heavy-{i}"))
            .start_handler(|_| lower_thread_priority(BACKGROUND_NICE))
            .build()
            .expect("the background pool starts")
    })
}

/// Nice value of the background pool's threads.
pub const BACKGROUND_NICE: i32 = 10;

/// Lowers the calling thread's scheduling priority (Linux: the nice value is per thread).
fn lower_thread_priority(nice: i32) {
    #[cfg(target_os = "linux")]
    // SAFETY: setpriority takes plain integers; `who = 0` is the calling thread.
    unsafe {
        if libc::setpriority(libc::PRIO_PROCESS, 0, nice) != 0 {
            tracing::warn!("cannot lower the priority of a heavy-work thread");
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = nice;
}

/// Hands the heap pages freed by finished work back to the operating system. glibc's malloc
/// keeps freed memory of its arenas for reuse and returns it only from the top of the heap, so
/// a job that peaked at a gigabyte would keep the process at a gigabyte after it ended or was
/// cancelled; `malloc_trim` releases every free page. Called when a job ends (it takes a few
/// milliseconds on a large heap, so not after every request).
pub fn return_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only walks the allocator's own free lists; it has no arguments
    // that could be invalid and is thread-safe in glibc.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// A quarter of the memory this process may use: the smaller of the machine's (`MemTotal`)
/// and its cgroup's limit (a container's), 1 GiB when neither can be read.
pub fn default_request_memory() -> u64 {
    let total = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|m| {
            m.lines()
                .find(|l| l.starts_with("MemTotal:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|kb| kb.parse::<u64>().ok())
        })
        .map(|kb| kb * 1024);
    let cgroup = std::fs::read_to_string("/sys/fs/cgroup/memory.max")
        .ok()
        .and_then(|v| v.trim().parse::<u64>().ok());
    let usable = match (total, cgroup) {
        (Some(t), Some(c)) => t.min(c),
        (Some(t), None) => t,
        (None, Some(c)) => c,
        (None, None) => 4 << 30,
    };
    usable / 4
}

/// Bytes in the units a person reads (`1.5 GB`, `320.0 GB`).
pub fn human_bytes(bytes: f64) -> String {
    const UNITS: [&str; 6] = ["B", "KB", "MB", "GB", "TB", "PB"];
    let mut v = bytes.max(0.0);
    let mut unit = 0;
    while v >= 1000.0 && unit + 1 < UNITS.len() {
        v /= 1000.0;
        unit += 1;
    }
    if unit == 0 {
        format!("{v:.0} B")
    } else {
        format!("{v:.1} {}", UNITS[unit])
    }
}

/// Seconds in the units a person reads (`40 s`, `1.5 s`, `3 ms`, `0.2 ms`).
pub fn human_seconds(seconds: f64) -> String {
    let s = seconds.max(0.0);
    if s >= 10.0 {
        format!("{s:.0} s")
    } else if s >= 1.0 {
        format!("{s:.1} s")
    } else if s >= 0.01 {
        format!("{:.0} ms", s * 1e3)
    } else {
        format!("{:.1} ms", s * 1e3)
    }
}

/// The default [`Budget::refusal_delay`].
pub const DEFAULT_REFUSAL_DELAY: Duration = Duration::from_millis(250);

impl Budget {
    /// `e`, after [`Budget::refusal_delay`] when it refuses the request for the budget.
    ///
    /// A client that sends over-budget work back to back is refused in microseconds, and
    /// then sends the next: the load benchmark's four such clients sent 4,000 refusals a
    /// second and doubled the p99 of everyone else. Waiting (a timer, nothing held) caps each
    /// at a few requests a second; a client that got one refusal loses a quarter second.
    pub async fn penalise(&self, e: UrsaError) -> UrsaError {
        let refused = match &e {
            UrsaError::ResourceExhausted { .. } | UrsaError::DeadlineExceeded { .. } => true,
            UrsaError::InvalidArgument { .. }
            | UrsaError::NotFound { .. }
            | UrsaError::TooLarge { .. }
            | UrsaError::Cancelled
            | UrsaError::Aborted(_)
            | UrsaError::Unavailable(_)
            | UrsaError::Unauthenticated(_)
            | UrsaError::PermissionDenied(_)
            | UrsaError::Internal(_) => false,
        };
        if refused && !self.refusal_delay.is_zero() {
            tokio::time::sleep(self.refusal_delay).await;
        }
        e
    }

    /// Admits work of `cost` described as `what` (`agglomerative clustering of 200000 x 1`),
    /// or refuses it naming the limit; `fits` says what would fit ("at most 27000 items"),
    /// `deadline` is the request's when it has one.
    pub fn admit(
        &self,
        what: &str,
        cost: Cost,
        fits: impl FnOnce(u64) -> String,
        deadline: Option<&Deadline>,
    ) -> Result<(), UrsaError> {
        let limit = self.max_request_memory;
        if cost.bytes.is_nan() || cost.bytes > limit as f64 {
            return Err(UrsaError::ResourceExhausted {
                what: what.to_string(),
                needed: format!("about {} of memory", human_bytes(cost.bytes)),
                limit: human_bytes(limit as f64),
                flag: "--max-request-memory",
                hint: fits(limit),
            });
        }
        if let Some(deadline) = deadline {
            let seconds = optimistic_seconds(cost);
            if seconds > deadline.total.as_secs_f64() {
                return Err(UrsaError::ResourceExhausted {
                    what: what.to_string(),
                    needed: format!("at least {} of computation", human_seconds(seconds)),
                    limit: human_seconds(deadline.total.as_secs_f64()),
                    flag: "the request's deadline (--request-deadline)",
                    hint: deadline.hint.to_string(),
                });
            }
        }
        Ok(())
    }

    /// The deadline of a synchronous request: the client's when it gave one shorter than
    /// the server's.
    pub fn deadline(&self, client: Option<Duration>) -> Deadline {
        let total = client.map_or(self.request_deadline, |c| c.min(self.request_deadline));
        Deadline {
            at: Instant::now() + total,
            total,
            hint: DEADLINE_HINT,
        }
    }
}

/// When a synchronous request must be done.
#[derive(Debug, Clone, Copy)]
pub struct Deadline {
    pub at: Instant,
    pub total: Duration,
    /// What a client refused for this deadline can do ([`DEADLINE_HINT`] unless the
    /// operation has no job to submit instead).
    pub hint: &'static str,
}

impl Deadline {
    /// The same deadline, with `hint` in its refusals.
    pub fn with_hint(self, hint: &'static str) -> Deadline {
        Deadline { hint, ..self }
    }

    /// `e` with the deadline's length filled in when it is the deadline's doing (work stopped
    /// by it answers a bare `DeadlineExceeded`, or `Cancelled` once the deadline passed).
    pub fn explain(&self, e: UrsaError) -> UrsaError {
        let exceeded = || UrsaError::DeadlineExceeded {
            seconds: self.total.as_secs_f64(),
            hint: self.hint.to_string(),
        };
        match e {
            // Before the deadline too: work whose pace shows it cannot finish in time stops
            // early ([`crate::work::Stop::check_pace`]).
            UrsaError::DeadlineExceeded { .. } => exceeded(),
            UrsaError::Cancelled if Instant::now() >= self.at => exceeded(),
            other => other,
        }
    }
}

/// The largest `n` with `cost(n)` within `limit` bytes (0 when even one does not fit), for
/// the "what would fit" of a refusal.
pub fn largest_fitting(limit: u64, cost: impl Fn(usize) -> Cost) -> usize {
    let fits = |n: usize| cost(n).bytes <= limit as f64;
    if !fits(1) {
        return 0;
    }
    let (mut lo, mut hi) = (1usize, 2usize);
    while fits(hi) && hi < (1 << 40) {
        lo = hi;
        hi *= 2;
    }
    while hi - lo > 1 {
        let mid = lo + (hi - lo) / 2;
        if fits(mid) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    lo
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn refusals_for_the_budget_wait_and_other_errors_do_not() {
        let b = Budget {
            max_request_memory: 1 << 30,
            request_deadline: Duration::from_secs(30),
            refusal_delay: Duration::from_millis(200),
        };
        let t = Instant::now();
        let e = b.penalise(UrsaError::deadline()).await;
        assert!(matches!(e, UrsaError::DeadlineExceeded { .. }));
        assert!(t.elapsed() >= Duration::from_millis(200));
        let t = Instant::now();
        let e = b.penalise(UrsaError::invalid("k", "too small")).await;
        assert!(matches!(e, UrsaError::InvalidArgument { .. }));
        assert!(
            t.elapsed() < Duration::from_millis(200),
            "no wait for a user error"
        );
    }

    #[test]
    fn refusals_name_the_limit_and_what_fits() {
        let b = Budget {
            max_request_memory: 1 << 30,
            request_deadline: Duration::from_secs(30),
            refusal_delay: Duration::ZERO,
        };
        let cost = Cost::values(200_000.0 * 200_000.0, 8);
        let e = b
            .admit("ward on 200000 items", cost, |l| format!("limit {l}"), None)
            .unwrap_err();
        let text = e.to_string();
        assert!(matches!(e, UrsaError::ResourceExhausted { .. }));
        assert!(text.contains("320.0 GB"), "{text}");
        assert!(text.contains("1.1 GB"), "{text}");
        assert!(text.contains("--max-request-memory"), "{text}");
        assert!(
            b.admit("small", Cost::values(10.0, 8), |_| String::new(), None)
                .is_ok()
        );
        // NaN costs (a broken estimate) are refused, not admitted.
        assert!(
            b.admit("nan", Cost::values(f64::NAN, 8), |_| String::new(), None)
                .is_err()
        );
        let d = b.deadline(Some(Duration::from_secs(1)));
        assert_eq!(d.total, Duration::from_secs(1));
        let slow = b
            .admit("slow", Cost::flops(1e15), |_| String::new(), Some(&d))
            .unwrap_err()
            .to_string();
        assert!(slow.contains("limit is 1.0 s"), "{slow}");
        assert!(slow.contains(DEADLINE_HINT), "{slow}");
        // An operation with no job to submit instead says what else to do.
        let short = b
            .deadline(Some(Duration::from_millis(2)))
            .with_hint("send less");
        let slow = b
            .admit("slow", Cost::flops(1e15), |_| String::new(), Some(&short))
            .unwrap_err()
            .to_string();
        assert!(slow.contains("limit is 2.0 ms"), "{slow}");
        assert!(slow.ends_with("; send less"), "{slow}");
        assert!(matches!(
            short.explain(UrsaError::deadline()),
            UrsaError::DeadlineExceeded { hint, .. } if hint == "send less"
        ));
    }

    #[test]
    fn seconds_read_as_a_person_writes_them() {
        let cases = [
            (40.2, "40 s"),
            (1.5, "1.5 s"),
            (0.0034, "3.4 ms"),
            (0.25, "250 ms"),
        ];
        for (seconds, text) in cases {
            assert_eq!(human_seconds(seconds), text);
        }
    }

    #[test]
    fn largest_fitting_is_the_boundary() {
        let n = largest_fitting(8_000_000, |n| Cost::values((n * n) as f64, 8));
        assert_eq!(n, 1000);
        assert_eq!(largest_fitting(4, |_| Cost::values(1.0, 8)), 0);
        assert!(default_request_memory() > 0);
    }
}
