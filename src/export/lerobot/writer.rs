//! A run's episodes as the files of a LeRobotDataset, written as they are read.
//!
//! The caller hands the steps of one episode after the other (`begin_episode`, `push` each
//! step, `end_episode`), then `finish`es; every call returns the files it completed, which
//! the caller sends on and forgets. What the writer holds is bounded whatever the size of
//! D: the data file being written (at most [`Layout::data_file_bytes`], lerobot's
//! `data_files_size_in_mb`: a new file starts before an episode that would pass it, as
//! lerobot's writer decides), up to [`BATCH_ROWS`] rows not yet encoded, the numbers of the
//! episode under way (for its quantiles), and the episodes' metadata rows of the current
//! `meta/episodes` file.

use std::collections::HashMap;
use std::sync::Arc;

use anyhow::{bail, Context};
use arrow_array::builder::{Float64Builder, Int64Builder, ListBuilder, StringBuilder};
use arrow_array::{
    ArrayRef, BinaryArray, BooleanArray, FixedSizeListArray, Float32Array, Int64Array, RecordBatch,
    StringArray, StructArray,
};
use arrow_schema::{DataType, Field, Fields, Schema, SchemaRef};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde_json::json;

use super::layout::{data_path, episodes_path, next_file, Dtype, Feature, Layout};
use super::stats::{AggregatedStats, FeatureStats, STAT_KEYS};
use crate::domain::frame::encode_png;
use crate::domain::Action;

/// Rows gathered before they are encoded into the open data file.
pub const BATCH_ROWS: usize = 1024;
/// A row group is closed once this much of it is buffered, so images do not pile up.
const ROW_GROUP_BYTES: usize = 8 << 20;
/// Episode rows gathered before they are encoded into the open episodes file.
const EPISODE_BATCH_ROWS: usize = 256;

/// One step of D as it is exported.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportStep {
    /// The observation as the learner reads it (pixels as b / 255).
    pub observation: Vec<f32>,
    /// The expert's label, or the executed action where the step has none (`labeled` false).
    pub action: Action,
    /// What the β-mixture executed: the expert's or the learner's action.
    pub executed_action: Action,
    pub labeled: bool,
    pub reward: f32,
    pub done: bool,
    pub beta: f32,
    pub policy_version: u32,
    pub iteration: u32,
}

/// A finished file of the dataset: its path under the dataset's folder and its bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetFile {
    pub path: String,
    pub bytes: Vec<u8>,
}

/// The values of a column not yet encoded.
#[derive(Debug)]
enum Pending {
    F32(Vec<f32>),
    I64(Vec<i64>),
    Bool(Vec<bool>),
    Png(Vec<Vec<u8>>),
}

/// What the statistics of the episode under way keep of one feature.
#[derive(Debug)]
enum EpisodeNumbers {
    /// Every value of each component.
    Components(Vec<Vec<f64>>),
    /// A 256-bin histogram of each channel's pixel bytes.
    Pixels(Vec<[u64; 256]>),
}

/// A data or episodes file being written, in memory.
struct OpenFile {
    chunk: u32,
    file: u32,
    writer: ArrowWriter<Vec<u8>>,
    /// Frames (or episodes) written to it.
    rows: u64,
}

impl OpenFile {
    fn size(&self) -> u64 {
        (self.writer.bytes_written() + self.writer.in_progress_size()) as u64
    }

    fn close(self, path: String) -> anyhow::Result<DatasetFile> {
        let bytes = self.writer.into_inner().context("closing a parquet file")?;
        Ok(DatasetFile { path, bytes })
    }
}

/// One row of `meta/episodes`.
struct EpisodeRow {
    index: u64,
    length: u64,
    data: (u32, u32),
    from: u64,
    stats: Vec<FeatureStats>,
}

/// Writes a run's episodes as a LeRobotDataset; see the module's doc.
pub struct LeRobotWriter {
    layout: Layout,
    data_schema: SchemaRef,
    episodes_schema: SchemaRef,
    properties: WriterProperties,
    /// The data file being written, and where the next one goes.
    data: Option<OpenFile>,
    next_data: (u32, u32),
    pending: Vec<Pending>,
    pending_rows: usize,
    /// Per feature, the numbers of the episode under way.
    episode: Vec<EpisodeNumbers>,
    /// The episode under way: its index, its first frame's index, its frames so far.
    episode_index: u64,
    episode_from: u64,
    episode_frames: u64,
    in_episode: bool,
    /// Frames written, over all episodes (the next frame's `index`).
    frames: u64,
    dataset_stats: Vec<AggregatedStats>,
    episodes: Option<OpenFile>,
    next_episodes: (u32, u32),
    episode_rows: Vec<EpisodeRow>,
}

fn item(dtype: DataType) -> Arc<Field> {
    Arc::new(Field::new("item", dtype, true))
}

fn image_fields() -> Fields {
    Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ])
}

/// The arrow type of a feature's column, as the `datasets` library writes it: a `Value` for
/// shape `[1]`, a fixed-size list for `[n]`, the `Image` struct for an image.
fn column_type(feature: &Feature) -> DataType {
    let value = match feature.dtype {
        Dtype::Float32 => DataType::Float32,
        Dtype::Int64 => DataType::Int64,
        Dtype::Bool => DataType::Boolean,
        Dtype::Image => return DataType::Struct(image_fields()),
    };
    if feature.is_scalar() {
        value
    } else {
        DataType::FixedSizeList(item(value), feature.width() as i32)
    }
}

fn stats_type(feature: &Feature, key: &str) -> DataType {
    let number = if key == "count" {
        DataType::Int64
    } else {
        DataType::Float64
    };
    if feature.dtype == Dtype::Image && key != "count" {
        // (channels, 1, 1), as lerobot keeps an image's statistics.
        DataType::List(item(DataType::List(item(DataType::List(item(number))))))
    } else {
        DataType::List(item(number))
    }
}

fn episodes_schema(layout: &Layout) -> Schema {
    let int = |name: &str| Field::new(name, DataType::Int64, false);
    let mut fields = vec![
        int("episode_index"),
        Field::new("tasks", DataType::List(item(DataType::Utf8)), false),
        int("length"),
        int("data/chunk_index"),
        int("data/file_index"),
        int("dataset_from_index"),
        int("dataset_to_index"),
    ];
    for feature in &layout.features {
        for key in STAT_KEYS.iter().chain(&["count"]) {
            fields.push(Field::new(
                format!("stats/{}/{key}", feature.key),
                stats_type(feature, key),
                false,
            ));
        }
    }
    fields.push(int("meta/episodes/chunk_index"));
    fields.push(int("meta/episodes/file_index"));
    Schema::new(fields)
}

/// The numbers `action` stands for: its values, or its index or indices.
fn action_numbers(action: &Action) -> Vec<f64> {
    match action {
        Action::Continuous(values) => values.iter().map(|&v| f64::from(v)).collect(),
        Action::Discrete(index) => vec![f64::from(*index)],
        Action::MultiDiscrete(indices) => indices.iter().map(|&i| f64::from(i)).collect(),
    }
}

/// A pixel's byte from its value b / 255.
fn pixel_byte(value: f32) -> u8 {
    (value * 255.0).round().clamp(0.0, 255.0) as u8
}

impl LeRobotWriter {
    pub fn new(layout: Layout) -> LeRobotWriter {
        let data_schema = Arc::new(Schema::new(
            layout
                .features
                .iter()
                .map(|f| Field::new(f.key, column_type(f), false))
                .collect::<Vec<_>>(),
        ));
        let episodes_schema = Arc::new(episodes_schema(&layout));
        let properties = WriterProperties::builder()
            .set_compression(Compression::SNAPPY)
            .build();
        let pending = layout.features.iter().map(Self::empty_pending).collect();
        let episode = layout.features.iter().map(Self::empty_numbers).collect();
        let dataset_stats = layout.features.iter().map(|_| Default::default()).collect();
        LeRobotWriter {
            layout,
            data_schema,
            episodes_schema,
            properties,
            data: None,
            next_data: (0, 0),
            pending,
            pending_rows: 0,
            episode,
            episode_index: 0,
            episode_from: 0,
            episode_frames: 0,
            in_episode: false,
            frames: 0,
            dataset_stats,
            episodes: None,
            next_episodes: (0, 0),
            episode_rows: Vec::new(),
        }
    }

    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    /// Frames written so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Episodes ended so far.
    pub fn episodes(&self) -> u64 {
        self.episode_index
    }

    fn empty_pending(feature: &Feature) -> Pending {
        match feature.dtype {
            Dtype::Float32 => Pending::F32(Vec::new()),
            Dtype::Int64 => Pending::I64(Vec::new()),
            Dtype::Bool => Pending::Bool(Vec::new()),
            Dtype::Image => Pending::Png(Vec::new()),
        }
    }

    fn empty_numbers(feature: &Feature) -> EpisodeNumbers {
        match feature.dtype {
            Dtype::Image => EpisodeNumbers::Pixels(vec![[0; 256]; feature.shape[2]]),
            _ => EpisodeNumbers::Components(vec![Vec::new(); feature.width()]),
        }
    }

    /// Starts an episode of `frames` frames: the open data file is closed first (and
    /// returned) when the episode would take it past the size bound, judged by its bytes per
    /// frame so far.
    pub fn begin_episode(&mut self, frames: u64) -> anyhow::Result<Vec<DatasetFile>> {
        if self.in_episode {
            bail!("an episode is already under way");
        }
        self.in_episode = true;
        self.episode_from = self.frames;
        self.episode_frames = 0;
        let mut done = Vec::new();
        if let Some(open) = &self.data {
            let size = open.size();
            let per_frame = size / open.rows.max(1);
            if open.rows > 0 && size + per_frame * frames >= self.layout.data_file_bytes {
                done.push(self.close_data()?);
            }
        }
        Ok(done)
    }

    /// Adds the episode's next step.
    pub fn push(&mut self, step: &ExportStep) -> anyhow::Result<()> {
        if !self.in_episode {
            bail!("a step outside an episode");
        }
        let layout = &self.layout;
        if step.observation.len() != layout.observation_dim {
            bail!(
                "a stored observation has {} values; the run's spec says {}",
                step.observation.len(),
                layout.observation_dim
            );
        }
        let state_from = layout.image.map_or(0, |image| image.values());
        for (k, feature) in layout.features.iter().enumerate() {
            if feature.dtype == Dtype::Image {
                let image = layout.image.context("an image column without an image")?;
                let start = image.newest_frame();
                let bytes: Vec<u8> = step.observation[start..image.values()]
                    .iter()
                    .map(|&v| pixel_byte(v))
                    .collect();
                if let EpisodeNumbers::Pixels(histograms) = &mut self.episode[k] {
                    for (i, &b) in bytes.iter().enumerate() {
                        histograms[i % image.channels][b as usize] += 1;
                    }
                }
                let png = encode_png(
                    image.width as u32,
                    image.height as u32,
                    image.channels as u8,
                    &bytes,
                )
                .context("encoding an image observation as PNG")?;
                if let Pending::Png(pngs) = &mut self.pending[k] {
                    pngs.push(png);
                }
                continue;
            }
            let numbers: Vec<f64> = match feature.key {
                "observation.state" => step.observation[state_from..]
                    .iter()
                    .map(|&v| f64::from(v))
                    .collect(),
                "action" => action_numbers(&step.action),
                "executed_action" => action_numbers(&step.executed_action),
                "next.reward" => vec![f64::from(step.reward)],
                "next.done" => vec![f64::from(u8::from(step.done))],
                "labeled" => vec![f64::from(u8::from(step.labeled))],
                "beta" => vec![f64::from(step.beta)],
                "policy_version" => vec![f64::from(step.policy_version)],
                "iteration" => vec![f64::from(step.iteration)],
                "timestamp" => vec![f64::from(self.episode_frames as f32 / layout.fps as f32)],
                "frame_index" => vec![self.episode_frames as f64],
                "episode_index" => vec![self.episode_index as f64],
                "index" => vec![self.frames as f64],
                "task_index" => vec![0.0],
                other => bail!("no values for the column {other}"),
            };
            if numbers.len() != feature.width() {
                bail!(
                    "{}: a stored step has {} values; the run's spec says {}",
                    feature.key,
                    numbers.len(),
                    feature.width()
                );
            }
            if let EpisodeNumbers::Components(components) = &mut self.episode[k] {
                for (component, &n) in components.iter_mut().zip(&numbers) {
                    component.push(n);
                }
            }
            match &mut self.pending[k] {
                Pending::F32(values) => values.extend(numbers.iter().map(|&n| n as f32)),
                Pending::I64(values) => values.extend(numbers.iter().map(|&n| n as i64)),
                Pending::Bool(values) => values.extend(numbers.iter().map(|&n| n != 0.0)),
                Pending::Png(_) => bail!("{}: numbers in an image column", feature.key),
            }
        }
        self.pending_rows += 1;
        self.episode_frames += 1;
        self.frames += 1;
        if self.pending_rows >= BATCH_ROWS {
            self.write_pending()?;
        }
        Ok(())
    }

    /// Ends the episode under way: its statistics join the dataset's and its row of
    /// `meta/episodes` is kept; returns an episodes file that filled up. An episode without
    /// frames is dropped.
    pub fn end_episode(&mut self) -> anyhow::Result<Vec<DatasetFile>> {
        if !self.in_episode {
            bail!("no episode under way");
        }
        self.in_episode = false;
        if self.episode_frames == 0 {
            return Ok(Vec::new());
        }
        self.write_pending()?;
        let features = &self.layout.features;
        let mut stats = Vec::with_capacity(features.len());
        for (k, feature) in features.iter().enumerate() {
            let numbers = std::mem::replace(&mut self.episode[k], Self::empty_numbers(feature));
            let feature_stats = match numbers {
                EpisodeNumbers::Components(mut components) => {
                    FeatureStats::of_components(&mut components)
                }
                EpisodeNumbers::Pixels(histograms) => {
                    FeatureStats::of_pixels(&histograms, self.episode_frames)
                }
            };
            self.dataset_stats[k].add(&feature_stats);
            stats.push(feature_stats);
        }
        let data = self
            .data
            .as_ref()
            .map(|open| (open.chunk, open.file))
            .context("an episode with frames but no data file")?;
        self.episode_rows.push(EpisodeRow {
            index: self.episode_index,
            length: self.episode_frames,
            data,
            from: self.episode_from,
            stats,
        });
        self.episode_index += 1;
        let mut done = Vec::new();
        if self.episode_rows.len() >= EPISODE_BATCH_ROWS {
            done.extend(self.write_episode_rows()?);
        }
        Ok(done)
    }

    /// Closes the last files and writes the metadata: the last data and episodes files, then
    /// `meta/tasks.parquet`, `meta/stats.json` and, last, `meta/info.json`, so that a dataset
    /// cut short has no `info.json` and does not load.
    pub fn finish(mut self) -> anyhow::Result<Vec<DatasetFile>> {
        if self.in_episode {
            bail!("an episode is still under way");
        }
        let mut done = Vec::new();
        if self.data.is_some() {
            done.push(self.close_data()?);
        }
        done.extend(self.write_episode_rows()?);
        if let Some(open) = self.episodes.take() {
            let path = episodes_path(open.chunk, open.file);
            done.push(open.close(path)?);
        }
        done.push(self.tasks_file()?);
        let mut stats = serde_json::Map::new();
        for (feature, aggregated) in self.layout.features.iter().zip(&self.dataset_stats) {
            if let Some(feature_stats) = aggregated.finish() {
                stats.insert(
                    feature.key.to_string(),
                    feature_stats.to_json(feature.dtype == Dtype::Image),
                );
            }
        }
        done.push(DatasetFile {
            path: "meta/stats.json".into(),
            bytes: serde_json::to_vec_pretty(&stats)?,
        });
        let info = self.layout.info_json(self.episode_index, self.frames);
        done.push(DatasetFile {
            path: "meta/info.json".into(),
            bytes: serde_json::to_vec_pretty(&info)?,
        });
        Ok(done)
    }

    fn close_data(&mut self) -> anyhow::Result<DatasetFile> {
        let open = self.data.take().context("no data file open")?;
        self.next_data = next_file(open.chunk, open.file);
        let path = data_path(open.chunk, open.file);
        open.close(path)
    }

    /// Encodes the pending rows into the open data file (opening one if none is).
    fn write_pending(&mut self) -> anyhow::Result<()> {
        if self.pending_rows == 0 {
            return Ok(());
        }
        let mut columns: Vec<ArrayRef> = Vec::with_capacity(self.pending.len());
        for (feature, pending) in self.layout.features.iter().zip(&mut self.pending) {
            let taken = std::mem::replace(pending, Self::empty_pending(feature));
            columns.push(Self::column(feature, taken)?);
        }
        let batch = RecordBatch::try_new(self.data_schema.clone(), columns)
            .context("assembling a batch of frames")?;
        self.pending_rows = 0;
        if self.data.is_none() {
            let (chunk, file) = self.next_data;
            self.data = Some(OpenFile {
                chunk,
                file,
                writer: ArrowWriter::try_new(
                    Vec::new(),
                    self.data_schema.clone(),
                    Some(self.properties.clone()),
                )?,
                rows: 0,
            });
        }
        let open = self.data.as_mut().context("no data file open")?;
        open.rows += batch.num_rows() as u64;
        open.writer.write(&batch)?;
        if open.writer.in_progress_size() >= ROW_GROUP_BYTES {
            open.writer.flush()?;
        }
        Ok(())
    }

    fn column(feature: &Feature, pending: Pending) -> anyhow::Result<ArrayRef> {
        let values: ArrayRef = match pending {
            Pending::F32(values) => Arc::new(Float32Array::from(values)),
            Pending::I64(values) => Arc::new(Int64Array::from(values)),
            Pending::Bool(values) => Arc::new(BooleanArray::from(values)),
            Pending::Png(pngs) => {
                let paths = StringArray::new_null(pngs.len());
                let bytes = BinaryArray::from_iter_values(pngs);
                return Ok(Arc::new(StructArray::try_new(
                    image_fields(),
                    vec![Arc::new(bytes), Arc::new(paths)],
                    None,
                )?));
            }
        };
        if feature.is_scalar() {
            return Ok(values);
        }
        let DataType::FixedSizeList(field, width) = column_type(feature) else {
            bail!("{}: not a list column", feature.key);
        };
        Ok(Arc::new(FixedSizeListArray::try_new(
            field, width, values, None,
        )?))
    }

    /// Encodes the kept episode rows into the open episodes file; returns the file when it
    /// has passed the size bound (the next rows go to a new one).
    fn write_episode_rows(&mut self) -> anyhow::Result<Vec<DatasetFile>> {
        if self.episode_rows.is_empty() {
            return Ok(Vec::new());
        }
        let rows = std::mem::take(&mut self.episode_rows);
        if self.episodes.is_none() {
            let (chunk, file) = self.next_episodes;
            self.episodes = Some(OpenFile {
                chunk,
                file,
                writer: ArrowWriter::try_new(
                    Vec::new(),
                    self.episodes_schema.clone(),
                    Some(self.properties.clone()),
                )?,
                rows: 0,
            });
        }
        let open = self.episodes.as_mut().context("no episodes file open")?;
        let batch = episode_batch(
            &self.layout,
            self.episodes_schema.clone(),
            &rows,
            (open.chunk, open.file),
        )?;
        open.rows += rows.len() as u64;
        open.writer.write(&batch)?;
        if open.size() < self.layout.data_file_bytes {
            return Ok(Vec::new());
        }
        let open = self.episodes.take().context("no episodes file open")?;
        self.next_episodes = next_file(open.chunk, open.file);
        let path = episodes_path(open.chunk, open.file);
        Ok(vec![open.close(path)?])
    }

    /// `meta/tasks.parquet`: the run's one task. lerobot reads it with pandas and looks tasks
    /// up by the frame's index, so the `task` column carries pandas' metadata naming it the
    /// index, as `DataFrame.to_parquet` writes it.
    fn tasks_file(&self) -> anyhow::Result<DatasetFile> {
        let pandas = json!({
            "index_columns": ["task"],
            "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode",
                "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
            "columns": [
                {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                    "numpy_type": "int64", "metadata": null},
                {"name": "task", "field_name": "task", "pandas_type": "unicode",
                    "numpy_type": "object", "metadata": null},
            ],
            "creator": {"library": "apprentice", "version": env!("CARGO_PKG_VERSION")},
            "pandas_version": "2.2.3",
        });
        let schema = Arc::new(Schema::new_with_metadata(
            vec![
                Field::new("task_index", DataType::Int64, false),
                Field::new("task", DataType::Utf8, false),
            ],
            HashMap::from([("pandas".to_string(), pandas.to_string())]),
        ));
        let batch = RecordBatch::try_new(
            schema.clone(),
            vec![
                Arc::new(Int64Array::from(vec![0])),
                Arc::new(StringArray::from(vec![self.layout.task.clone()])),
            ],
        )?;
        let mut writer = ArrowWriter::try_new(Vec::new(), schema, Some(self.properties.clone()))?;
        writer.write(&batch)?;
        Ok(DatasetFile {
            path: "meta/tasks.parquet".into(),
            bytes: writer.into_inner()?,
        })
    }
}

/// The `meta/episodes` rows of `rows`, in episodes file `at`.
fn episode_batch(
    layout: &Layout,
    schema: SchemaRef,
    rows: &[EpisodeRow],
    at: (u32, u32),
) -> anyhow::Result<RecordBatch> {
    let ints = |f: &dyn Fn(&EpisodeRow) -> u64| -> ArrayRef {
        Arc::new(Int64Array::from_iter_values(
            rows.iter().map(|r| f(r) as i64),
        ))
    };
    let mut tasks = ListBuilder::new(StringBuilder::new());
    for _ in rows {
        tasks.values().append_value(&layout.task);
        tasks.append(true);
    }
    let mut columns: Vec<ArrayRef> = vec![
        ints(&|r| r.index),
        Arc::new(tasks.finish()),
        ints(&|r| r.length),
        ints(&|r| u64::from(r.data.0)),
        ints(&|r| u64::from(r.data.1)),
        ints(&|r| r.from),
        ints(&|r| r.from + r.length),
    ];
    for (k, feature) in layout.features.iter().enumerate() {
        let image = feature.dtype == Dtype::Image;
        for key in STAT_KEYS {
            let values = |r: &EpisodeRow| -> Vec<f64> {
                r.stats[k]
                    .values(key)
                    .map(<[f64]>::to_vec)
                    .unwrap_or_default()
            };
            if image {
                let mut list =
                    ListBuilder::new(ListBuilder::new(ListBuilder::new(Float64Builder::new())));
                for row in rows {
                    for v in values(row) {
                        list.values().values().values().append_value(v);
                        list.values().values().append(true);
                        list.values().append(true);
                    }
                    list.append(true);
                }
                columns.push(Arc::new(list.finish()));
            } else {
                let mut list = ListBuilder::new(Float64Builder::new());
                for row in rows {
                    list.values().append_slice(&values(row));
                    list.append(true);
                }
                columns.push(Arc::new(list.finish()));
            }
        }
        let mut counts = ListBuilder::new(Int64Builder::new());
        for row in rows {
            counts.values().append_value(row.stats[k].count as i64);
            counts.append(true);
        }
        columns.push(Arc::new(counts.finish()));
    }
    columns.push(ints(&|_| u64::from(at.0)));
    columns.push(ints(&|_| u64::from(at.1)));
    debug_assert!(columns.iter().all(|c| c.len() == rows.len()));
    RecordBatch::try_new(schema, columns).context("assembling the episodes' rows")
}

#[cfg(test)]
mod tests {
    use std::fs::File;

    use arrow_array::cast::AsArray;
    use arrow_array::types::Int64Type;
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    use serde_json::Value;

    use super::*;
    use crate::domain::RunSpec;
    use crate::export::lerobot::LeRobotReader;

    fn spec(json: Value) -> RunSpec {
        RunSpec::from_json(json).expect("a valid spec")
    }

    fn step(observation: Vec<f32>, k: usize) -> ExportStep {
        ExportStep {
            observation,
            action: Action::Discrete((k % 3) as u32),
            executed_action: Action::Discrete(0),
            labeled: true,
            reward: 1.0,
            done: false,
            beta: 0.5,
            policy_version: 2,
            iteration: 2,
        }
    }

    /// Writes `episodes` (their lengths) with `observation(k)` as each step's observation;
    /// returns the files.
    fn write(
        layout: Layout,
        episodes: &[usize],
        observation: impl Fn(usize) -> Vec<f32>,
    ) -> Vec<DatasetFile> {
        let mut writer = LeRobotWriter::new(layout);
        let mut files = Vec::new();
        let mut k = 0;
        for &length in episodes {
            files.extend(writer.begin_episode(length as u64).expect("begin"));
            for _ in 0..length {
                writer.push(&step(observation(k), k)).expect("a step");
                k += 1;
            }
            files.extend(writer.end_episode().expect("end"));
        }
        files.extend(writer.finish().expect("finish"));
        files
    }

    /// A reader of the parquet file `bytes` (through a file: the crate's readers take one).
    fn read(bytes: &[u8]) -> parquet::arrow::arrow_reader::ParquetRecordBatchReader {
        let mut file = tempfile::tempfile().expect("a file");
        std::io::Write::write_all(&mut file, bytes).expect("written");
        ParquetRecordBatchReaderBuilder::try_new(file)
            .expect("parquet")
            .build()
            .expect("a reader")
    }

    fn int_column(bytes: &[u8], column: &str) -> Vec<i64> {
        read(bytes)
            .flat_map(|batch| {
                let batch = batch.expect("a batch");
                let values = batch.column_by_name(column).expect(column).clone();
                values.as_primitive::<Int64Type>().values().to_vec()
            })
            .collect()
    }

    #[test]
    fn large_datasets_take_more_files_and_read_back_whole() {
        let spec = spec(serde_json::json!({
            "name": "cartpole-bc", "observation_dim": 4,
            "action_space": {"discrete": {"n": 3}}, "algorithm": "dagger",
            "quota": {"steps": 100}, "iterations": 2,
        }));
        let mut layout = Layout::for_run(&spec, None);
        // Small files: about two episodes of 300 frames each.
        layout.data_file_bytes = 16 << 10;
        let observation = |k: usize| (0..4).map(|j| (k * 4 + j) as f32 * 0.01).collect();
        let lengths = [300, 250, 400, 300, 350, 200];
        let files = write(layout, &lengths, observation);
        let data: Vec<&DatasetFile> = files
            .iter()
            .filter(|f| f.path.starts_with("data/"))
            .collect();
        assert!(
            data.len() >= 3,
            "{:?}",
            files.iter().map(|f| &f.path).collect::<Vec<_>>()
        );
        assert_eq!(data[1].path, "data/chunk-000/file-001.parquet");
        assert_eq!(
            files.last().map(|f| f.path.as_str()),
            Some("meta/info.json")
        );
        // Every episode lies in one file, and the episodes' rows say where.
        let episodes = files
            .iter()
            .find(|f| f.path == "meta/episodes/chunk-000/file-000.parquet")
            .expect("the episodes' file");
        let from = int_column(&episodes.bytes, "dataset_from_index");
        let to = int_column(&episodes.bytes, "dataset_to_index");
        let file_index = int_column(&episodes.bytes, "data/file_index");
        let mut start = 0;
        for (e, &length) in lengths.iter().enumerate() {
            assert_eq!((from[e], to[e]), (start, start + length as i64));
            start += length as i64;
            let rows = int_column(&data[file_index[e] as usize].bytes, "episode_index");
            assert_eq!(rows.iter().filter(|&&i| i == e as i64).count(), length);
        }
        // Read back as transitions: every frame, in order.
        let root = tempfile::tempdir().expect("tempdir");
        for file in &files {
            let path = root.path().join(&file.path);
            std::fs::create_dir_all(path.parent().expect("a parent")).expect("folders");
            std::fs::write(&path, &file.bytes).expect("a file");
        }
        let mut reader = LeRobotReader::open(root.path(), &spec).expect("a dataset");
        let mut transitions = Vec::new();
        while let Some(batch) = reader.next_batch().expect("a batch") {
            transitions.extend(batch);
        }
        assert_eq!(transitions.len(), lengths.iter().sum::<usize>());
        for (k, t) in transitions.iter().enumerate() {
            assert_eq!(t.observation, observation(k));
            assert_eq!(t.action, Action::Discrete((k % 3) as u32));
        }
        assert_eq!((transitions[300].episode, transitions[300].t), (1, 0));
        let info: Value = serde_json::from_slice(&files.last().expect("info").bytes).expect("JSON");
        assert_eq!(info["total_frames"], 1800);
        assert!(File::open(root.path().join("meta/tasks.parquet")).is_ok());
    }

    #[test]
    fn a_pixel_run_stores_pngs_and_per_channel_stats() {
        let spec = spec(serde_json::json!({
            "name": "track-pixels", "observation_dim": 2 * 4 * 5 * 3 + 1,
            "action_space": {"discrete": {"n": 3}}, "algorithm": "dagger",
            "learner": {"kind": "cnn", "image_height": 4, "image_width": 5, "image_channels": 3,
                "frame_stack": 2},
            "quota": {"steps": 100}, "iterations": 2,
        }));
        let layout = Layout::for_run(&spec, Some(20));
        // Old frame black, newest frame: red 1.0, green 0.2, blue 0; then the speed.
        let observation = |_k: usize| {
            let mut o = vec![0.0; 60];
            o.extend((0..20).flat_map(|_| [1.0, 51.0 / 255.0, 0.0]));
            o.push(0.7);
            o
        };
        let files = write(layout, &[3], observation);
        let stats = files
            .iter()
            .find(|f| f.path == "meta/stats.json")
            .expect("stats");
        let stats: Value = serde_json::from_slice(&stats.bytes).expect("JSON");
        let mean = &stats["observation.image"]["mean"];
        for (c, want) in [1.0, 0.2, 0.0].iter().enumerate() {
            let got = mean[c][0][0].as_f64().expect("(3, 1, 1) numbers");
            assert!((got - want).abs() < 1e-12, "channel {c}: {got}");
        }
        assert_eq!(
            stats["observation.state"]["max"][0]
                .as_f64()
                .map(|v| v as f32),
            Some(0.7)
        );
        let data = files
            .iter()
            .find(|f| f.path.starts_with("data/"))
            .expect("data");
        for batch in read(&data.bytes) {
            let batch = batch.expect("a batch");
            let images = batch.column_by_name("observation.image").expect("images");
            let pngs = images.as_struct().column_by_name("bytes").expect("bytes");
            let png = pngs.as_binary::<i32>().value(0);
            assert!(png.starts_with(b"\x89PNG\r\n\x1a\n"));
            let timestamps = batch.column_by_name("timestamp").expect("timestamps");
            let timestamps = timestamps.as_primitive::<arrow_array::types::Float32Type>();
            assert_eq!(timestamps.values().to_vec(), vec![0.0, 0.05, 0.1]);
        }
    }
}
