//! Plain types of the service and their validation, the bottom layer. A value of one of these
//! types has been checked: a [`RunSpec`] is consistent, a [`Step`] fits its run. Transports
//! parse into these types and never pass unchecked wire data further in.
//!
//! Everything here is data and the rules on it: no simulator, no learner, no storage, no
//! transport. A check that needs a simulator takes what it says about itself
//! ([`SimulatorShape`]) as an argument.

pub mod algorithm;
pub mod beta;
pub mod dataset;
pub mod env;
pub mod error;
pub mod evaluation;
pub mod failure;
pub mod frame;
pub mod interval;
pub mod irl;
pub mod labeling;
pub mod learner;
pub mod limits;
pub mod live;
pub mod queue;
pub mod run;
pub mod space;
pub mod step;
pub mod strict_json;
mod validate;
pub mod version;

pub use algorithm::{Algorithm, AlgorithmOptions};
pub use beta::BetaSchedule;
pub use dataset::{DatasetInfo, DatasetKind, Transition};
pub use env::{EnvSpec, SimulatorShape};
pub use error::{ApiError, FieldError};
pub use evaluation::{
    Evaluation, EvaluationEpisode, EvaluationRequest, EvaluationSource, Validation, ValidationGoal,
};
pub use failure::{Failure, FailureCause, Failures};
pub use frame::{Frame, MediaType};
pub use interval::ScoreInterval;
pub use irl::{IrlOptions, PpoConfig, RewardClass, RewardUpdate, RlSolver};
pub use labeling::{ExpertKind, Labeling, QueueOrder, WebhookSpec};
pub use learner::{
    ConvLayerSpec, FeatureMapSpec, LearnerError, LearnerSpec, LogisticConfig, NeuralConfig,
};
pub use live::{ControlLost, LateAction, LiveSpec};
pub use queue::{QueueEntry, QueueStats};
pub use run::{IterationSummary, Quota, Run, RunSpec, RunStatus};
pub use space::{Action, ActionError, ActionSpace};
pub use step::{observation_from_bytes, observation_to_bytes, Step};
pub use version::{IterationStats, PolicyMeta};
