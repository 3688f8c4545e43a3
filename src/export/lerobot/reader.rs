//! A LeRobotDataset's frames read back as the transitions of an uploaded dataset, so that
//! demonstrations recorded with lerobot feed BC, GUITAR, FILTER and MM.
//!
//! Read from each `data/chunk-*/file-*.parquet` in order, a batch of rows at a time:
//! `observation.state` is the observation, `action` the action, `episode_index` the episode
//! and `frame_index` the time step t. Every other column is ignored, except apprentice's own
//! `labeled`: a row it marks false carries the executed action, not an expert's, and is left
//! out. A column whose shape does not fit the run is refused, naming it; a row that does
//! not fit (an action out of the run's bounds) names its file, its row and the column.

use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::cast::AsArray;
use arrow_array::types::{
    Float32Type, Float64Type, Int16Type, Int32Type, Int64Type, Int8Type, UInt16Type, UInt32Type,
    UInt64Type, UInt8Type,
};
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::DataType;
use parquet::arrow::arrow_reader::{ParquetRecordBatchReader, ParquetRecordBatchReaderBuilder};
use parquet::arrow::ProjectionMask;

use crate::domain::{Action, ActionSpace, RunSpec, Transition};

/// Rows read from a file at a time.
const READ_BATCH_ROWS: usize = 4096;

/// The columns the import reads; every other is ignored.
const OBSERVATION: &str = "observation.state";
const ACTION: &str = "action";
const EPISODE: &str = "episode_index";
const FRAME: &str = "frame_index";
const LABELED: &str = "labeled";

/// Why a folder could not be read as the run's transitions.
#[derive(Debug, thiserror::Error)]
pub enum DatasetReadError {
    #[error("{0}")]
    NotADataset(String),
    /// A column is missing, or its type or shape does not fit the run.
    #[error("{column}: {message}")]
    Column { column: String, message: String },
    /// One row does not fit the run.
    #[error("{file}, row {row}: {message}")]
    Row {
        file: String,
        row: u64,
        message: String,
    },
    #[error("{file}: {message}")]
    File { file: String, message: String },
}

fn column_error(column: &str, message: impl Into<String>) -> DatasetReadError {
    DatasetReadError::Column {
        column: column.to_string(),
        message: message.into(),
    }
}

/// The frames of a LeRobotDataset folder, as transitions of a run, a batch at a time.
pub struct LeRobotReader {
    root: PathBuf,
    files: Vec<PathBuf>,
    next_file: usize,
    current: Option<(String, ParquetRecordBatchReader)>,
    /// Rows of the current file read so far.
    row: u64,
    spec: RunSpec,
    /// Rows `labeled` marked false, left out.
    pub unlabeled_rows: u64,
}

/// The data files under `root/data`, in lerobot's order (sorted paths).
fn data_files(root: &Path) -> Result<Vec<PathBuf>, DatasetReadError> {
    let data = root.join("data");
    let chunks = std::fs::read_dir(&data).map_err(|err| {
        DatasetReadError::NotADataset(format!(
            "{} is not a LeRobotDataset folder: no data/ folder in it ({err})",
            root.display()
        ))
    })?;
    let mut files = Vec::new();
    for chunk in chunks.flatten() {
        let Ok(entries) = std::fs::read_dir(chunk.path()) else {
            continue;
        };
        for entry in entries.flatten() {
            let path = entry.path();
            if path.extension().is_some_and(|e| e == "parquet") {
                files.push(path);
            }
        }
    }
    files.sort();
    if files.is_empty() {
        return Err(DatasetReadError::NotADataset(format!(
            "{} holds no data/*/*.parquet file",
            root.display()
        )));
    }
    Ok(files)
}

impl LeRobotReader {
    /// Opens the dataset in `root` for a run of `spec`; checks that there are data files.
    pub fn open(root: &Path, spec: &RunSpec) -> Result<LeRobotReader, DatasetReadError> {
        Ok(LeRobotReader {
            root: root.to_path_buf(),
            files: data_files(root)?,
            next_file: 0,
            current: None,
            row: 0,
            spec: spec.clone(),
            unlabeled_rows: 0,
        })
    }

    fn name(&self, path: &Path) -> String {
        path.strip_prefix(&self.root)
            .unwrap_or(path)
            .display()
            .to_string()
    }

    /// Opens `path`, reading only the columns the import needs; checks their types.
    fn open_file(&self, path: &Path) -> Result<ParquetRecordBatchReader, DatasetReadError> {
        let name = self.name(path);
        let file_error = |message: String| DatasetReadError::File {
            file: name.clone(),
            message,
        };
        let file = File::open(path).map_err(|e| file_error(e.to_string()))?;
        let builder = ParquetRecordBatchReaderBuilder::try_new(file)
            .map_err(|e| file_error(format!("not a parquet file: {e}")))?;
        let schema = builder.schema().clone();
        let mut wanted = Vec::new();
        for column in [OBSERVATION, ACTION, EPISODE, FRAME, LABELED] {
            match schema.index_of(column) {
                Ok(i) => wanted.push(i),
                Err(_) if column == LABELED => {}
                Err(_) if column == OBSERVATION && schema.index_of("observation.image").is_ok() => {
                    return Err(column_error(
                        "observation.image",
                        "image observations cannot be imported (datasets hold observations as \
                         numbers); give the dataset an observation.state column",
                    ))
                }
                Err(_) => {
                    let columns: Vec<&str> =
                        schema.fields().iter().map(|f| f.name().as_str()).collect();
                    return Err(column_error(
                        column,
                        format!("{name} has no such column (it has {})", columns.join(", ")),
                    ));
                }
            }
        }
        let mask = ProjectionMask::roots(builder.parquet_schema(), wanted);
        builder
            .with_projection(mask)
            .with_batch_size(READ_BATCH_ROWS)
            .build()
            .map_err(|e| file_error(e.to_string()))
    }

    /// The next batch of transitions; `None` once every file is read. A batch may be empty
    /// (every row of it unlabeled).
    pub fn next_batch(&mut self) -> Result<Option<Vec<Transition>>, DatasetReadError> {
        loop {
            if self.current.is_none() {
                let Some(path) = self.files.get(self.next_file).cloned() else {
                    return Ok(None);
                };
                self.next_file += 1;
                self.row = 0;
                let reader = self.open_file(&path)?;
                self.current = Some((self.name(&path), reader));
            }
            let Some((name, reader)) = self.current.as_mut() else {
                continue;
            };
            let name = name.clone();
            match reader.next() {
                None => self.current = None,
                Some(Err(err)) => {
                    return Err(DatasetReadError::File {
                        file: name,
                        message: err.to_string(),
                    })
                }
                Some(Ok(batch)) => return self.transitions(&name, &batch).map(Some),
            }
        }
    }

    fn transitions(
        &mut self,
        file: &str,
        batch: &RecordBatch,
    ) -> Result<Vec<Transition>, DatasetReadError> {
        let column = |name: &str| {
            batch
                .column_by_name(name)
                .ok_or_else(|| column_error(name, "missing"))
        };
        let observation_dim = self.spec.observation_dim as usize;
        let observations = rows(column(OBSERVATION)?, OBSERVATION)?;
        let actions = rows(column(ACTION)?, ACTION)?;
        let episodes = rows(column(EPISODE)?, EPISODE)?;
        let frames = rows(column(FRAME)?, FRAME)?;
        let labeled = batch
            .column_by_name(LABELED)
            .map(|c| rows(c, LABELED))
            .transpose()?;
        check_width(
            &observations,
            OBSERVATION,
            observation_dim,
            "observation_dim",
        )?;
        let action_width = match &self.spec.action_space {
            ActionSpace::Continuous { low, .. } => low.len(),
            ActionSpace::Discrete { .. } => 1,
            ActionSpace::MultiDiscrete { nvec } => nvec.len(),
        };
        check_width(&actions, ACTION, action_width, "action space")?;
        check_width(&episodes, EPISODE, 1, "episode number")?;
        check_width(&frames, FRAME, 1, "time step")?;
        let mut transitions = Vec::with_capacity(batch.num_rows());
        for i in 0..batch.num_rows() {
            let row = self.row;
            self.row += 1;
            if labeled.as_ref().is_some_and(|l| l.values(i)[0] == 0.0) {
                self.unlabeled_rows += 1;
                continue;
            }
            let row_error = |message: String| DatasetReadError::Row {
                file: file.to_string(),
                row,
                message,
            };
            let action = action_of(actions.values(i), &self.spec.action_space)
                .map_err(|m| row_error(format!("{ACTION}: {m}")))?;
            let whole = |value: f64, name: &str| -> Result<u64, DatasetReadError> {
                if value >= 0.0 && value.fract() == 0.0 && value <= u32::MAX as f64 {
                    Ok(value as u64)
                } else {
                    Err(row_error(format!(
                        "{name}: {value} is not a whole number from 0 to {}",
                        u32::MAX
                    )))
                }
            };
            let transition = Transition {
                episode: whole(episodes.values(i)[0], EPISODE)?,
                t: whole(frames.values(i)[0], FRAME)? as u32,
                observation: observations.values(i).iter().map(|&v| v as f32).collect(),
                action,
                simulator_state: Vec::new(),
            };
            transition.validate(&self.spec).map_err(|e| {
                let column = match e.field.as_str() {
                    f if f.starts_with("observation") => OBSERVATION,
                    f if f.starts_with("action") => ACTION,
                    _ => EPISODE,
                };
                row_error(format!("{column}: {}", e.message))
            })?;
            transitions.push(transition);
        }
        Ok(transitions)
    }
}

/// A column's rows, each a few numbers: `width` numbers per row, row-major.
struct Rows {
    width: usize,
    numbers: Vec<f64>,
}

impl Rows {
    fn values(&self, row: usize) -> &[f64] {
        &self.numbers[row * self.width..(row + 1) * self.width]
    }
}

fn check_width(
    rows: &Rows,
    column: &str,
    wanted: usize,
    what: &str,
) -> Result<(), DatasetReadError> {
    if rows.width == wanted || rows.numbers.is_empty() {
        return Ok(());
    }
    Err(column_error(
        column,
        format!(
            "{} values a frame; the run's {what} takes {wanted}",
            rows.width
        ),
    ))
}

/// The numbers of a column of numbers (any integer or float type, or booleans as 0 and 1).
fn numbers(array: &ArrayRef, column: &str) -> Result<Vec<f64>, DatasetReadError> {
    if array.null_count() > 0 {
        return Err(column_error(column, "has empty (null) values"));
    }
    macro_rules! cast {
        ($t:ty) => {
            array
                .as_primitive::<$t>()
                .values()
                .iter()
                .map(|&v| v as f64)
                .collect()
        };
    }
    Ok(match array.data_type() {
        DataType::Float32 => cast!(Float32Type),
        DataType::Float64 => cast!(Float64Type),
        DataType::Int8 => cast!(Int8Type),
        DataType::Int16 => cast!(Int16Type),
        DataType::Int32 => cast!(Int32Type),
        DataType::Int64 => cast!(Int64Type),
        DataType::UInt8 => cast!(UInt8Type),
        DataType::UInt16 => cast!(UInt16Type),
        DataType::UInt32 => cast!(UInt32Type),
        DataType::UInt64 => cast!(UInt64Type),
        DataType::Boolean => array
            .as_boolean()
            .iter()
            .map(|b| f64::from(u8::from(b.unwrap_or(false))))
            .collect(),
        other => return Err(column_error(column, format!("holds {other}, not numbers"))),
    })
}

/// A column of scalars, or of lists of one length (fixed-size or not).
fn rows(array: &ArrayRef, column: &str) -> Result<Rows, DatasetReadError> {
    let rows = array.len();
    let list = |values: &ArrayRef, width: usize| -> Result<Rows, DatasetReadError> {
        Ok(Rows {
            width,
            numbers: numbers(values, column)?,
        })
    };
    match array.data_type() {
        DataType::FixedSizeList(_, width) => {
            let lists = array.as_fixed_size_list();
            if lists.null_count() > 0 {
                return Err(column_error(column, "has empty (null) rows"));
            }
            let width = *width as usize;
            let values = lists.values().slice(lists.offset() * width, rows * width);
            list(&values, width)
        }
        DataType::List(_) | DataType::LargeList(_) => {
            let (offsets, values): (Vec<usize>, ArrayRef) = match array.data_type() {
                DataType::List(_) => {
                    let lists = array.as_list::<i32>();
                    let offsets = lists.offsets().iter().map(|&o| o as usize).collect();
                    (offsets, lists.values().clone())
                }
                _ => {
                    let lists = array.as_list::<i64>();
                    let offsets = lists.offsets().iter().map(|&o| o as usize).collect();
                    (offsets, lists.values().clone())
                }
            };
            if array.null_count() > 0 {
                return Err(column_error(column, "has empty (null) rows"));
            }
            let width = offsets
                .get(1)
                .zip(offsets.first())
                .map_or(0, |(b, a)| b - a);
            if offsets.windows(2).any(|w| w[1] - w[0] != width) {
                return Err(column_error(
                    column,
                    "rows of different lengths; every frame must have as many values",
                ));
            }
            let start = offsets.first().copied().unwrap_or(0);
            let end = offsets.last().copied().unwrap_or(0);
            list(&values.slice(start, end - start), width)
        }
        _ => list(array, 1),
    }
}

/// The action `values` stand for in `space`: the vector, or the index (a whole number).
fn action_of(values: &[f64], space: &ActionSpace) -> Result<Action, String> {
    let index = |v: f64| -> Result<u32, String> {
        if v >= 0.0 && v.fract() == 0.0 && v <= u32::MAX as f64 {
            Ok(v as u32)
        } else {
            Err(format!(
                "{v} is not an action index (a whole number, 0 or more)"
            ))
        }
    };
    Ok(match space {
        ActionSpace::Continuous { .. } => {
            Action::Continuous(values.iter().map(|&v| v as f32).collect())
        }
        ActionSpace::Discrete { .. } => Action::Discrete(index(values[0])?),
        ActionSpace::MultiDiscrete { .. } => {
            Action::MultiDiscrete(values.iter().map(|&v| index(v)).collect::<Result<_, _>>()?)
        }
    })
}
