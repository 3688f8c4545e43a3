//! The compute pool: the one door to the blocking threads that every piece of CPU-heavy work
//! goes through, so that none of it runs on the async runtime that serves ingest, `Act` and
//! health, and so that no more of it runs at once than the machine has cores.
//!
//! A job waits for a permit of a semaphore with as many permits as the pool has threads
//! (`--compute-threads`, by default the core count) and then runs on tokio's blocking pool,
//! holding the permit until it returns. Work comes in two lanes:
//!
//! - **background**: the trainer's fits, evaluations, reward and RL players, and its restore
//!   and replay after a restart. However many runs fit at once, they hold at most one permit
//!   fewer than the pool has (when it has two or more), so the other lane always finds a
//!   thread free of them.
//! - **request**: work a client is waiting on: `Act`, `Reward` and `SampleResets` over many
//!   states, the uncertainty scores of a batch at ingest, the encoding of a big policy. It
//!   waits only for other requests' jobs, never behind a queue of fits.
//!
//! A background job takes its lane's permit and then a thread's, always in that order, and a
//! request only a thread's; a job gives both back when it returns and never asks for another
//! from inside (the jobs are plain closures; one that wants several cores, like the feature
//! computation of a logistic fit, uses scoped threads within its own permit), so the pool
//! cannot deadlock.
//!
//! Whatever panics in a job comes back as a [`Panicked`] error carrying the panic's message
//! and what was running, for the trainer to record, retry and, after too many in a row, fail
//! the run with, and for a request to answer INTERNAL with.

use std::any::Any;
use std::fmt;
use std::num::NonZeroUsize;
use std::sync::Arc;

use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio::task::JoinError;

use super::faults::Work;

/// The most threads the pool may be given.
pub const MAX_COMPUTE_THREADS: usize = 1024;

/// The pool's size unless `--compute-threads` says otherwise: the cores this process may use.
pub fn default_compute_threads() -> usize {
    std::thread::available_parallelism().map_or(1, NonZeroUsize::get)
}

/// Which lane a job waits in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Lane {
    /// A client waits on it.
    Request,
    /// A run's trainer does it.
    Background,
}

impl Lane {
    pub fn of(work: Work) -> Lane {
        match work {
            Work::Fit | Work::Evaluation | Work::RewardPlayer | Work::RlPlayer | Work::Trainer => {
                Lane::Background
            }
            Work::Act
            | Work::Reward
            | Work::Resets
            | Work::Uncertainty
            | Work::Encoding
            | Work::Scene
            | Work::Export => Lane::Request,
        }
    }
}

/// The bounded pool of threads CPU-heavy jobs run on.
#[derive(Debug, Clone)]
pub struct ComputePool {
    threads: usize,
    /// One permit per job running, in either lane.
    running: Arc<Semaphore>,
    /// One permit per background job running: `threads − 1` of them (1 for a pool of one),
    /// so background work alone never takes every thread.
    background: Arc<Semaphore>,
}

/// The permits a running job holds; dropping it lets the next job in.
struct Admission {
    _running: OwnedSemaphorePermit,
    _background: Option<OwnedSemaphorePermit>,
}

impl ComputePool {
    /// A pool of `threads` threads (at least 1).
    pub fn new(threads: usize) -> Self {
        let threads = threads.clamp(1, MAX_COMPUTE_THREADS);
        ComputePool {
            threads,
            running: Arc::new(Semaphore::new(threads)),
            background: Arc::new(Semaphore::new((threads - 1).max(1))),
        }
    }

    /// How many jobs may run at once.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// Threads free at this moment.
    pub fn idle_threads(&self) -> usize {
        self.running.available_permits()
    }

    /// Waits for a thread in `lane`. A background job takes its lane's permit first, so that
    /// waiting fits queue there and not ahead of requests for the last thread.
    async fn admit(&self, lane: Lane) -> Admission {
        let background = match lane {
            Lane::Background => Some(
                self.background
                    .clone()
                    .acquire_owned()
                    .await
                    .expect("the pool never closes its semaphores"),
            ),
            Lane::Request => None,
        };
        let running = self
            .running
            .clone()
            .acquire_owned()
            .await
            .expect("the pool never closes its semaphores");
        Admission {
            _running: running,
            _background: background,
        }
    }

    /// Runs `job` on a blocking thread once `lane` has a thread free, and returns what it
    /// returned, or how it ended (a panic) as tokio's [`JoinError`].
    pub async fn run<T: Send + 'static>(
        &self,
        lane: Lane,
        job: impl FnOnce() -> T + Send + 'static,
    ) -> Result<T, JoinError> {
        let admission = self.admit(lane).await;
        tokio::task::spawn_blocking(move || {
            let _admission = admission;
            job()
        })
        .await
    }
}

/// A piece of work that panicked, and what the panic said.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Panicked {
    pub work: Work,
    pub message: String,
}

impl fmt::Display for Panicked {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "the {} panicked: {}", self.work.as_str(), self.message)
    }
}

impl std::error::Error for Panicked {}

/// What a panic said: its payload when that is text (`panic!("…")` makes a `&str` or a
/// `String`), otherwise a placeholder.
pub fn panic_message(payload: &(dyn Any + Send)) -> String {
    if let Some(text) = payload.downcast_ref::<&str>() {
        text.to_string()
    } else if let Some(text) = payload.downcast_ref::<String>() {
        text.clone()
    } else {
        "a panic whose payload is not text".to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::time::{Duration, Instant};

    #[test]
    fn panic_messages_are_read_from_either_kind_of_text() {
        let caught = std::panic::catch_unwind(|| panic!("index {} out of bounds", 7))
            .expect_err("it panics");
        assert_eq!(panic_message(caught.as_ref()), "index 7 out of bounds");
        let caught = std::panic::catch_unwind(|| panic!("plain")).expect_err("it panics");
        assert_eq!(panic_message(caught.as_ref()), "plain");
        let caught =
            std::panic::catch_unwind(|| std::panic::panic_any(42u8)).expect_err("it panics");
        assert_eq!(
            panic_message(caught.as_ref()),
            "a panic whose payload is not text"
        );
    }

    /// How many jobs run at once, and the most that ever did.
    #[derive(Default)]
    struct Gauge {
        now: AtomicUsize,
        peak: AtomicUsize,
    }

    impl Gauge {
        fn hold(&self, for_: Duration) {
            let now = self.now.fetch_add(1, Ordering::SeqCst) + 1;
            self.peak.fetch_max(now, Ordering::SeqCst);
            std::thread::sleep(for_);
            self.now.fetch_sub(1, Ordering::SeqCst);
        }
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn the_pool_runs_at_most_its_threads_and_keeps_one_from_background_work() {
        let pool = ComputePool::new(3);
        let (all, background) = (Arc::new(Gauge::default()), Arc::new(Gauge::default()));
        let fits: Vec<_> = (0..12)
            .map(|_| {
                let (pool, all, background) = (pool.clone(), all.clone(), background.clone());
                tokio::spawn(async move {
                    pool.run(Lane::Background, move || {
                        let job = Duration::from_millis(40);
                        std::thread::scope(|s| {
                            s.spawn(|| background.hold(job));
                            all.hold(job);
                        });
                    })
                    .await
                })
            })
            .collect();
        tokio::time::sleep(Duration::from_millis(10)).await;
        // Twelve fits of 40 ms, two at a time, take 240 ms; a request behind them would wait
        // that long, but it has the third thread to itself.
        let asked = Instant::now();
        let started = pool
            .run(Lane::Request, {
                let all = all.clone();
                move || {
                    let started = asked.elapsed();
                    all.hold(Duration::from_millis(5));
                    started
                }
            })
            .await
            .expect("the request runs");
        assert!(started < Duration::from_millis(150), "{started:?}");
        for fit in fits {
            fit.await.expect("joined").expect("the fit runs");
        }
        assert_eq!(background.peak.load(Ordering::SeqCst), 2);
        assert!(all.peak.load(Ordering::SeqCst) <= 3);
        assert_eq!(pool.idle_threads(), 3);
    }

    #[tokio::test]
    async fn a_pool_of_one_thread_runs_both_lanes_on_it() {
        let pool = ComputePool::new(0);
        assert_eq!(pool.threads(), 1);
        let fit = pool.run(Lane::Background, || 2).await.expect("runs");
        let act = pool.run(Lane::Request, || 3).await.expect("runs");
        assert_eq!(fit + act, 5);
        let panicked = pool
            .run(Lane::Request, || -> u8 { panic!("boom") })
            .await
            .expect_err("a panic is an error");
        assert!(panicked.is_panic());
        assert_eq!(pool.idle_threads(), 1, "a panic gives its thread back");
    }
}
