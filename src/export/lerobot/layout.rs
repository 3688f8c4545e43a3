//! Which columns a run's steps become, and `meta/info.json`.
//!
//! LeRobot names the columns a policy reads (`observation.state`, `observation.image`,
//! `action`) and the ones that place a frame (`timestamp`, `frame_index`, `episode_index`,
//! `index`, `task_index`); `next.reward` and `next.done` are what its older datasets carry of
//! the environment. apprentice adds its own, so that a DAgger dataset stays replayable: the
//! action that was executed (the β-mixture's choice, `executed_action`), the β and the policy
//! version it was collected under, its iteration, and whether the expert labeled it.
//!
//! A pixel run (a CNN learner whose image is 1, 3 or 4 channels) stores the newest frame of
//! each observation as `observation.image`, a PNG in the `{bytes, path}` struct the
//! `datasets` library's `Image` feature reads: PIL decodes it, so the dataset loads without
//! ffmpeg or a video decoder (lerobot's videos need one). Older frames of a stack are the
//! frames before it in the episode; the values after the image are `observation.state`.

use serde_json::{json, Map, Value};

use crate::domain::{ActionSpace, LearnerSpec, RunSpec};

/// The format version lerobot checks on load (`CODEBASE_VERSION` in its dataset_metadata.py).
pub const CODEBASE_VERSION: &str = "v3.0";
/// Files per `chunk-NNN` folder (lerobot's `DEFAULT_CHUNK_SIZE`).
pub const CHUNKS_SIZE: u32 = 1000;
/// A data file is closed before an episode would take it past this size (lerobot's
/// `data_files_size_in_mb`, 100 by default). Each file is built in memory before it is
/// sent, so this bounds what an export holds.
pub const DATA_FILE_SIZE_MB: u32 = 64;
/// lerobot's default for videos; an apprentice export has none, but the field is read.
const VIDEO_FILE_SIZE_MB: u32 = 200;
/// The frame rate of a run that gives none and whose simulator has none of its own.
pub const DEFAULT_FPS: u32 = 10;
pub const MAX_FPS: u32 = 1000;

/// The path lerobot's `data_path` template gives chunk `chunk`, file `file`.
pub fn data_path(chunk: u32, file: u32) -> String {
    format!("data/chunk-{chunk:03}/file-{file:03}.parquet")
}

/// The path of an episodes metadata file (lerobot's `DEFAULT_EPISODES_PATH`).
pub fn episodes_path(chunk: u32, file: u32) -> String {
    format!("meta/episodes/chunk-{chunk:03}/file-{file:03}.parquet")
}

/// The (chunk, file) after `(chunk, file)` (lerobot's `update_chunk_file_indices`).
pub fn next_file(chunk: u32, file: u32) -> (u32, u32) {
    if file + 1 == CHUNKS_SIZE {
        (chunk + 1, 0)
    } else {
        (chunk, file + 1)
    }
}

/// How a feature's values are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    Float32,
    Int64,
    Bool,
    /// A PNG in a `{bytes, path}` struct.
    Image,
}

impl Dtype {
    pub fn as_str(self) -> &'static str {
        match self {
            Dtype::Float32 => "float32",
            Dtype::Int64 => "int64",
            Dtype::Bool => "bool",
            Dtype::Image => "image",
        }
    }
}

/// One column of the data files, as `meta/info.json` describes it.
#[derive(Debug, Clone, PartialEq)]
pub struct Feature {
    pub key: &'static str,
    pub dtype: Dtype,
    /// `[1]` for a scalar column, `[n]` for a vector, `[height, width, channels]` for an image.
    pub shape: Vec<usize>,
    pub names: Option<Vec<String>>,
}

impl Feature {
    fn new(key: &'static str, dtype: Dtype, shape: Vec<usize>) -> Feature {
        Feature {
            key,
            dtype,
            shape,
            names: None,
        }
    }

    /// Values a frame holds of it (an image's are its pixels' channels).
    pub fn width(&self) -> usize {
        self.shape.iter().product()
    }

    /// A scalar column (`datasets.Value`) rather than a list.
    pub fn is_scalar(&self) -> bool {
        self.shape == [1]
    }

    fn info(&self) -> Value {
        json!({
            "dtype": self.dtype.as_str(),
            "shape": self.shape,
            "names": self.names,
        })
    }
}

/// The image part of a pixel run's observation: `frames` × height × width × channels values
/// at its start, oldest frame first.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageLayout {
    pub height: usize,
    pub width: usize,
    pub channels: usize,
    pub frames: usize,
}

impl ImageLayout {
    pub fn values(&self) -> usize {
        self.frames * self.height * self.width * self.channels
    }

    /// Where the newest frame starts in the observation.
    pub fn newest_frame(&self) -> usize {
        (self.frames - 1) * self.height * self.width * self.channels
    }
}

/// How a run's steps are laid out as LeRobot frames.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    pub fps: u32,
    /// The one task every frame has (task_index 0): the run's name.
    pub task: String,
    /// The simulator's name, as lerobot's `robot_type`.
    pub robot_type: Option<String>,
    pub observation_dim: usize,
    /// A pixel run's image; `None` stores the whole observation as `observation.state`.
    pub image: Option<ImageLayout>,
    /// Values of `observation.state` (the whole observation, or what follows the image).
    pub state_dim: usize,
    pub action_space: ActionSpace,
    /// The data file size past which a new file is started, in bytes.
    pub data_file_bytes: u64,
    /// The columns of the data files, in their order.
    pub features: Vec<Feature>,
}

/// The frame rate of a built-in simulator: one frame per control step (`track`'s dt = 0.1 s,
/// `cartpole`'s τ = 0.02 s); `None` for the grid worlds, whose steps have no duration.
pub fn simulator_fps(spec: &RunSpec) -> Option<u32> {
    match spec.environment.as_ref()?.name.as_str() {
        "track" => Some(10),
        "cartpole" => Some(50),
        _ => None,
    }
}

/// The image of a pixel run's CNN learner, when it is one PNG can hold (1, 3 or 4 channels).
fn image_layout(spec: &RunSpec) -> Option<ImageLayout> {
    let LearnerSpec::Cnn(config) = &spec.learner else {
        return None;
    };
    let image = ImageLayout {
        height: config.image_height,
        width: config.image_width,
        channels: config.image_channels.max(1),
        frames: config.frame_stack.max(1),
    };
    let fits = image.height > 0
        && image.width > 0
        && matches!(image.channels, 1 | 3 | 4)
        && image.values() <= spec.observation_dim as usize;
    fits.then_some(image)
}

impl Layout {
    /// The layout of `spec`'s steps at `fps` frames a second (the simulator's, or
    /// [`DEFAULT_FPS`], when `None`).
    pub fn for_run(spec: &RunSpec, fps: Option<u32>) -> Layout {
        let fps = fps.or_else(|| simulator_fps(spec)).unwrap_or(DEFAULT_FPS);
        let observation_dim = spec.observation_dim as usize;
        let image = image_layout(spec);
        let state_dim = observation_dim - image.map_or(0, |i| i.values());
        let mut features = Vec::new();
        if state_dim > 0 {
            let mut state = Feature::new("observation.state", Dtype::Float32, vec![state_dim]);
            if image.is_none() && spec.observation_names.len() == state_dim {
                state.names = Some(spec.observation_names.clone());
            }
            features.push(state);
        }
        if let Some(image) = image {
            let mut feature = Feature::new(
                "observation.image",
                Dtype::Image,
                vec![image.height, image.width, image.channels],
            );
            feature.names = Some(vec!["height".into(), "width".into(), "channels".into()]);
            features.push(feature);
        }
        let action = match &spec.action_space {
            ActionSpace::Continuous { low, .. } => (Dtype::Float32, low.len()),
            ActionSpace::Discrete { .. } => (Dtype::Int64, 1),
            ActionSpace::MultiDiscrete { nvec } => (Dtype::Int64, nvec.len()),
        };
        let mut labeled_action = Feature::new("action", action.0, vec![action.1]);
        if matches!(spec.action_space, ActionSpace::Continuous { .. })
            && spec.action_names.len() == action.1
        {
            labeled_action.names = Some(spec.action_names.clone());
        }
        features.push(labeled_action);
        features.push(Feature::new("executed_action", action.0, vec![action.1]));
        for (key, dtype) in [
            ("next.reward", Dtype::Float32),
            ("next.done", Dtype::Bool),
            ("labeled", Dtype::Bool),
            ("beta", Dtype::Float32),
            ("policy_version", Dtype::Int64),
            ("iteration", Dtype::Int64),
            // lerobot's DEFAULT_FEATURES, in its order.
            ("timestamp", Dtype::Float32),
            ("frame_index", Dtype::Int64),
            ("episode_index", Dtype::Int64),
            ("index", Dtype::Int64),
            ("task_index", Dtype::Int64),
        ] {
            features.push(Feature::new(key, dtype, vec![1]));
        }
        Layout {
            fps,
            task: spec.name.clone(),
            robot_type: spec.environment.as_ref().map(|env| env.name.clone()),
            observation_dim,
            image,
            state_dim,
            action_space: spec.action_space.clone(),
            data_file_bytes: u64::from(DATA_FILE_SIZE_MB) << 20,
            features,
        }
    }

    pub fn feature(&self, key: &str) -> Option<&Feature> {
        self.features.iter().find(|f| f.key == key)
    }

    /// `meta/info.json` for a dataset of `episodes` episodes and `frames` frames, as lerobot's
    /// `DatasetInfo.to_dict` writes it.
    pub fn info_json(&self, episodes: u64, frames: u64) -> Value {
        let features: Map<String, Value> = self
            .features
            .iter()
            .map(|f| (f.key.to_string(), f.info()))
            .collect();
        json!({
            "codebase_version": CODEBASE_VERSION,
            "fps": self.fps,
            "features": features,
            "total_episodes": episodes,
            "total_frames": frames,
            "total_tasks": 1,
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": (self.data_file_bytes >> 20).max(1),
            "video_files_size_in_mb": VIDEO_FILE_SIZE_MB,
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": null,
            "robot_type": self.robot_type,
            "splits": {"train": format!("0:{episodes}")},
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(json: Value) -> RunSpec {
        RunSpec::from_json(json).expect("a valid spec")
    }

    fn base() -> Value {
        json!({
            "name": "reach-dagger",
            "observation_dim": 4,
            "action_space": {"continuous": {"low": [-1.0, -1.0], "high": [1.0, 1.0]}},
            "algorithm": "dagger",
            "quota": {"steps": 100},
            "iterations": 3,
        })
    }

    #[test]
    fn a_state_run_has_lerobots_columns_and_apprentices() {
        let layout = Layout::for_run(&spec(base()), None);
        let keys: Vec<_> = layout.features.iter().map(|f| f.key).collect();
        assert_eq!(
            keys,
            [
                "observation.state",
                "action",
                "executed_action",
                "next.reward",
                "next.done",
                "labeled",
                "beta",
                "policy_version",
                "iteration",
                "timestamp",
                "frame_index",
                "episode_index",
                "index",
                "task_index"
            ]
        );
        assert_eq!(
            layout.feature("observation.state").map(|f| f.width()),
            Some(4)
        );
        assert_eq!(layout.feature("action").map(|f| f.width()), Some(2));
        assert_eq!(layout.fps, DEFAULT_FPS);
        let info = layout.info_json(3, 30);
        assert_eq!(info["codebase_version"], "v3.0");
        assert_eq!(info["features"]["action"]["shape"], json!([2]));
        assert_eq!(info["features"]["next.done"]["dtype"], "bool");
        assert_eq!(info["splits"]["train"], "0:3");
    }

    #[test]
    fn fps_comes_from_the_flag_then_the_simulator() {
        let mut json = base();
        json["environment"] = json!({"name": "cartpole"});
        json["observation_dim"] = json!(4);
        json["action_space"] = json!({"discrete": {"n": 2}});
        let spec = spec(json);
        assert_eq!(Layout::for_run(&spec, None).fps, 50);
        assert_eq!(Layout::for_run(&spec, Some(25)).fps, 25);
        let action = Layout::for_run(&spec, None);
        let action = action.feature("action").expect("an action column");
        assert_eq!(
            (action.dtype, action.shape.clone()),
            (Dtype::Int64, vec![1])
        );
    }

    #[test]
    fn a_pixel_run_stores_its_newest_frame_as_an_image() {
        let mut json = base();
        // Two stacked 8 x 6 RGB frames and one extra value (a speed).
        json["observation_dim"] = json!(2 * 8 * 6 * 3 + 1);
        json["learner"] = json!({"kind": "cnn", "image_height": 8, "image_width": 6,
            "image_channels": 3, "frame_stack": 2});
        let layout = Layout::for_run(&spec(json), None);
        let image = layout
            .feature("observation.image")
            .expect("an image column");
        assert_eq!(
            (image.dtype, image.shape.clone()),
            (Dtype::Image, vec![8, 6, 3])
        );
        assert_eq!(
            layout.feature("observation.state").map(|f| f.width()),
            Some(1)
        );
        assert_eq!(layout.image.map(|i| i.newest_frame()), Some(8 * 6 * 3));
    }
}
