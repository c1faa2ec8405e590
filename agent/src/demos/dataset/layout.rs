//! The dataset's files: where each lives, their Parquet schemas, atomic Parquet writes and
//! typed reads, and the check that a folder holds nothing else.

use super::error::{DatasetError, invalid, io};
use arrow_array::{Array, ArrayRef, FixedSizeListArray, Float32Array, RecordBatch};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Episodes per data chunk directory.
pub const CHUNK_SIZE: usize = 1000;
/// The episode table.
pub const EPISODES_FILE: &str = "meta/episodes/chunk-000/file-000.parquet";
/// LeRobot v3 keeps the task strings here: a pandas frame indexed by task, column `task_index`.
pub const TASKS_FILE: &str = "meta/tasks.parquet";
/// Features, counts and the recording settings.
pub const INFO_FILE: &str = "meta/info.json";
/// Statistics of state, action and reward.
pub const STATS_FILE: &str = "meta/stats.json";

fn vec3_type() -> DataType {
    DataType::FixedSizeList(Arc::new(Field::new("item", DataType::Float32, false)), 3)
}

/// The schema of an episode's data file; interactive-imitation datasets (`chunk > 0`)
/// add the expert's chunk label and who acted ([`LABEL_COLUMNS`]).
pub fn frame_schema(chunk: u32) -> Arc<Schema> {
    let mut fields = vec![
        Field::new("observation.images.wrist_rgb", DataType::Binary, false),
        Field::new("observation.images.wrist_depth", DataType::Binary, false),
        Field::new("observation.state", vec3_type(), false),
        Field::new("action", vec3_type(), false),
        Field::new("episode_index", DataType::Int64, false),
        Field::new("frame_index", DataType::Int64, false),
        Field::new("timestamp", DataType::Float32, false),
        Field::new("next.reward", DataType::Float64, false),
        Field::new("next.done", DataType::Boolean, false),
        Field::new("next.terminated", DataType::Boolean, false),
        Field::new("next.truncated", DataType::Boolean, false),
        Field::new("index", DataType::Int64, false),
        Field::new("task_index", DataType::Int64, false),
    ];
    if chunk > 0 {
        let label = DataType::FixedSizeList(Arc::new(Field::new("item", vec3_type(), false)), chunk as i32);
        fields.extend([
            Field::new(LABEL_COLUMNS[0], label, false),
            Field::new(LABEL_COLUMNS[1], vec3_type(), false),
            Field::new(LABEL_COLUMNS[2], DataType::Boolean, false),
            Field::new(LABEL_COLUMNS[3], DataType::Int64, false),
        ]);
    }
    Arc::new(Schema::new(fields))
}

/// The columns interactive-imitation datasets add: the expert's next targets from the frame's
/// state (`[chunk, 3]`), what was commanded, whether the expert acted, the DAgger round.
pub const LABEL_COLUMNS: [&str; 4] = ["action.expert_chunk", "action.executed", "dagger.expert_acted", "dagger.round"];

/// A column of `[steps, 3]` chunks (each chunk `steps` 3-vectors).
pub fn chunk_array(chunks: &[&[[f32; 3]]], steps: usize) -> ArrayRef {
    let flat = vec3_array(chunks.iter().flat_map(|c| c.iter().copied()));
    let item = Arc::new(Field::new("item", vec3_type(), false));
    Arc::new(FixedSizeListArray::try_new(item, steps as i32, flat, None).expect("steps vectors per row"))
}

/// The schema of the episode table.
pub fn episode_schema() -> Arc<Schema> {
    Arc::new(Schema::new(vec![
        Field::new("episode_index", DataType::Int64, false),
        Field::new("length", DataType::Int64, false),
        Field::new("seed", DataType::Int64, false),
        Field::new("tissue", DataType::Utf8, false),
        Field::new("score", DataType::Float64, false),
        Field::new("coverage", DataType::Float64, false),
        Field::new("penalty", DataType::Float64, false),
        Field::new("dataset_from_index", DataType::Int64, false),
        Field::new("dataset_to_index", DataType::Int64, false),
        Field::new("data/chunk_index", DataType::Int64, false),
        Field::new("data/file_index", DataType::Int64, false),
    ]))
}

/// A column of 3-vectors.
pub fn vec3_array(values: impl Iterator<Item = [f32; 3]>) -> ArrayRef {
    let flat: Vec<f32> = values.flatten().collect();
    let item = Arc::new(Field::new("item", DataType::Float32, false));
    Arc::new(FixedSizeListArray::try_new(item, 3, Arc::new(Float32Array::from(flat)), None).expect("3 values per row"))
}

/// Relative path of an episode's data file.
pub fn data_path(episode: usize) -> String {
    format!("data/chunk-{:03}/file-{:03}.parquet", episode / CHUNK_SIZE, episode % CHUNK_SIZE)
}

/// Writes `batch` to `path` atomically (see [`crate::files::write_atomically`]).
pub fn write_parquet(path: &Path, batch: RecordBatch) -> Result<(), DatasetError> {
    crate::files::write_atomically(path, |file| {
        let mut w = ArrowWriter::try_new(file, batch.schema(), None).map_err(std::io::Error::other)?;
        w.write(&batch).map_err(std::io::Error::other)?;
        w.close().map_err(std::io::Error::other)?;
        Ok(())
    })
    .map_err(io(path))
}

/// Every record batch of a Parquet file.
pub fn read_parquet(path: &Path) -> Result<Vec<RecordBatch>, DatasetError> {
    let file = std::fs::File::open(path).map_err(io(path))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .and_then(|b| b.build())
        .map_err(|e| invalid(path, format!("not a readable Parquet file: {e}")))?;
    reader.collect::<Result<Vec<_>, _>>().map_err(|e| invalid(path, e))
}

/// The column `name` of `batch` as `T`, or an error naming it.
pub fn column<'a, T: 'static>(batch: &'a RecordBatch, name: &str, path: &Path) -> Result<&'a T, DatasetError> {
    batch
        .column_by_name(name)
        .and_then(|c| c.as_any().downcast_ref::<T>())
        .ok_or_else(|| invalid(path, format!("no column `{name}` of the expected type")))
}

/// Every file under `root` must belong to the format; `*.tmp` leftovers of an interrupted write
/// are removed when `clean` is set.
pub fn check_files(root: &Path, clean: bool) -> Result<(), DatasetError> {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) -> std::io::Result<()> {
        for entry in std::fs::read_dir(dir)? {
            let path = entry?.path();
            if path.is_dir() { walk(&path, out)? } else { out.push(path) }
        }
        Ok(())
    }
    let mut files = Vec::new();
    walk(root, &mut files).map_err(io(root))?;
    for path in files {
        let rel = path.strip_prefix(root).unwrap().to_string_lossy().replace('\\', "/");
        if rel.ends_with(".tmp") {
            if clean {
                std::fs::remove_file(&path).map_err(io(&path))?;
            }
            continue;
        }
        let is_data = rel.strip_prefix("data/chunk-").and_then(|r| r.split_once("/file-")).is_some_and(|(c, f)| {
            c.len() == 3
                && c.chars().all(|x| x.is_ascii_digit())
                && f.strip_suffix(".parquet").is_some_and(|n| n.len() == 3 && n.chars().all(|x| x.is_ascii_digit()))
        });
        if !(is_data || rel == INFO_FILE || rel == STATS_FILE || rel == EPISODES_FILE || rel == TASKS_FILE) {
            return Err(invalid(&path, "not part of a TissueScan dataset (foreign file)"));
        }
    }
    Ok(())
}
