//! The supervisor: which background tasks each unfinished run has, started when the run is
//! created or loaded and tracked so that shutdown can wait for them.
//!
//! Every unfinished run has a trainer; a run whose labels come from an expert service also
//! has a webhook expert. The tasks themselves live in the layer above the core (`trainer`,
//! `webhook`); whoever starts the server hands them in as [`RunTasks`], so the core never
//! imports them.

use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, OnceLock, Weak};

use tokio_util::task::TaskTracker;

use crate::domain::ExpertKind;
use crate::service::run::RunHandle;
use crate::service::Service;

/// One background task of one run, until the run completes or the service shuts down. A
/// closure, so the layer above can hand its tasks what the core does not know of (the
/// webhook experts' HTTP client).
pub type RunTask = Arc<
    dyn Fn(Arc<Service>, Arc<RunHandle>) -> Pin<Box<dyn Future<Output = ()> + Send>> + Send + Sync,
>;

/// The background tasks a run may have.
#[derive(Clone)]
pub struct RunTasks {
    /// Fits each iteration's version and publishes it.
    pub trainer: RunTask,
    /// Labels the run's queue by calling its expert service.
    pub webhook_expert: RunTask,
}

pub struct Supervisor {
    tasks: RunTasks,
    /// What the tasks are handed: the core they run against, set once it is assembled. Weak,
    /// since the core holds the supervisor.
    service: OnceLock<Weak<Service>>,
    /// Every task started, so shutdown waits for them.
    tracker: TaskTracker,
}

impl Supervisor {
    pub fn new(tasks: RunTasks) -> Self {
        Supervisor {
            tasks,
            service: OnceLock::new(),
            tracker: TaskTracker::new(),
        }
    }

    /// Hands the tasks started from now on `service`.
    pub fn serve(&self, service: &Arc<Service>) {
        // Set once, by `Service::start`; a second call would hand the same core.
        let _ = self.service.set(Arc::downgrade(service));
    }

    /// Starts the background tasks of `run`, if it is unfinished (neither completed nor
    /// failed).
    pub fn start(&self, run: &Arc<RunHandle>) {
        if run.state().status.is_finished() {
            return;
        }
        // None only while the core is being dropped: no task is started for it then.
        let Some(service) = self.service.get().and_then(Weak::upgrade) else {
            return;
        };
        let service = &service;
        if run.spec.labeling.expert == ExpertKind::Webhook {
            self.tracker
                .spawn((self.tasks.webhook_expert)(service.clone(), run.clone()));
        }
        self.tracker
            .spawn((self.tasks.trainer)(service.clone(), run.clone()));
    }

    /// The tracker of every task started, which shutdown closes and waits on.
    pub fn tracker(&self) -> &TaskTracker {
        &self.tracker
    }
}
