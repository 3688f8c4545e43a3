//! The LeRobotDataset v3 format (huggingface/lerobot, `codebase_version` "v3.0"): a folder of
//! parquet files and JSON metadata.
//!
//! ```text
//! meta/info.json                          codebase_version, fps, features (dtype, shape, names)
//! meta/stats.json                         min, max, mean, std, count, q01…q99 of each feature
//! meta/tasks.parquet                      task (the pandas index) → task_index
//! meta/episodes/chunk-000/file-000.parquet  one row per episode: where its frames are, its stats
//! data/chunk-000/file-000.parquet         the frames, many episodes a file, a new file past the size bound
//! ```
//!
//! [`layout`] says which columns a run's steps become; [`writer`] turns a run's episodes into
//! those files, a page at a time, holding one file and one episode's numbers at most;
//! [`stats`] computes the statistics as lerobot does; [`reader`] reads a LeRobotDataset's
//! frames back as the transitions of an uploaded dataset.

pub mod layout;
pub mod reader;
pub mod stats;
pub mod writer;

pub use layout::{Feature, Layout, DEFAULT_FPS, MAX_FPS};
pub use reader::{DatasetReadError, LeRobotReader};
pub use writer::{DatasetFile, ExportStep, LeRobotWriter};
