//! The door to the blocking pool that the trainer's heavy work runs on (fits, evaluations, the
//! reward and RL players), so that none of it runs on the async runtime. Whatever panics there
//! comes back as a [`Panicked`] error carrying the panic's message and what was running, for
//! the trainer to record, retry and, after too many in a row, fail the run with.

use std::any::Any;
use std::fmt;

use super::faults::{FaultPoint, Work};
use super::Service;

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

impl Service {
    /// Runs `job`, a piece of run `run`'s `work`, on the blocking pool and returns its result;
    /// a panic in it is returned as a [`Panicked`] error.
    pub async fn compute<T: Send + 'static>(
        &self,
        run: &str,
        work: Work,
        job: impl FnOnce() -> anyhow::Result<T> + Send + 'static,
    ) -> anyhow::Result<T> {
        let (faults, run) = (self.faults.clone(), run.to_string());
        let joined = tokio::task::spawn_blocking(move || {
            faults.at(FaultPoint::Work { run: &run, work });
            job()
        })
        .await;
        match joined {
            Ok(result) => result,
            Err(join) => match join.try_into_panic() {
                Ok(payload) => Err(Panicked {
                    work,
                    message: panic_message(payload.as_ref()),
                }
                .into()),
                // Cancelled: the runtime is shutting down under it.
                Err(join) => Err(join.into()),
            },
        }
    }
}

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
}
