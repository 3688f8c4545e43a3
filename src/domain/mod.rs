//! Plain types of the service and their validation. A value of one of these types has been
//! checked: a [`RunSpec`] is consistent, a [`Step`] fits its run. Transports parse into these
//! types and never pass unchecked wire data further in.

pub mod dataset;
pub mod error;
pub mod labeling;
pub mod run;
pub mod space;
pub mod step;

pub use dataset::{DatasetInfo, DatasetKind, Transition};
pub use error::{ApiError, FieldError};
pub use labeling::{ExpertKind, Labeling, QueueOrder, WebhookSpec};
pub use run::{
    Algorithm, AlgorithmOptions, BetaSchedule, Evaluation, IrlOptions, IterationSummary, Quota,
    Run, RunSpec, RunStatus,
};
pub use space::{Action, ActionSpace};
pub use step::Step;
