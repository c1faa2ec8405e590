//! Demonstration datasets on disk, after LeRobot v3 (see `docs/dataset.md`):
//!
//! ```text
//! meta/info.json                              features, fps, counts, the environment's config
//! meta/stats.json                             min / max / mean / std of state, action, reward
//! meta/episodes/chunk-000/file-000.parquet    one row per finished episode
//! data/chunk-CCC/file-FFF.parquet             the frames of episode 1000 * CCC + FFF
//! ```
//!
//! Each episode's frames are one Parquet file, written to a temporary name and renamed, and the
//! episode table and `info.json` are rewritten the same way after it: whatever stops a
//! collection, the episode table lists exactly the complete episodes.

use arrow_array::{
    Array, ArrayRef, BinaryArray, BooleanArray, FixedSizeListArray, Float32Array, Float64Array, Int64Array,
    RecordBatch, StringArray,
};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use tissue_scan_core::image_io::decode_png;

/// Recording rate (the paper's 4 Hz).
pub const FPS: f64 = 4.0;
/// Episodes per data chunk directory.
pub const CHUNK_SIZE: usize = 1000;
const EPISODES_FILE: &str = "meta/episodes/chunk-000/file-000.parquet";
/// LeRobot v3 keeps the task strings here: a pandas frame indexed by task, column `task_index`.
const TASKS_FILE: &str = "meta/tasks.parquet";

/// Everything that can go wrong with a dataset; each names the file.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A file is not what the dataset format says it must be.
    #[error("{path}: {reason}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| DatasetError::Io { path: path.to_path_buf(), source }
}

fn invalid(path: &Path, reason: impl std::fmt::Display) -> DatasetError {
    DatasetError::Invalid { path: path.to_path_buf(), reason: reason.to_string() }
}

/// One recorded step: the observation before the action, the action, what followed.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// Wrist RGB as PNG.
    pub rgb_png: Vec<u8>,
    /// Wrist depth as 16-bit greyscale PNG, millimetres (0 = invalid).
    pub depth_png: Vec<u8>,
    /// Tip position (m).
    pub state: [f32; 3],
    /// Commanded next tip position (m).
    pub action: [f32; 3],
    /// Reward of the step.
    pub reward: f64,
    /// The step ended the episode by termination.
    pub terminated: bool,
    /// The step ended the episode by truncation.
    pub truncated: bool,
}

/// One recorded episode.
#[derive(Clone, Debug, PartialEq)]
pub struct Episode {
    /// Episode index in the dataset.
    pub index: usize,
    /// Seed it was reset with.
    pub seed: u64,
    /// Tissue model.
    pub tissue: String,
    /// Final score, coverage and penalty.
    pub score: f64,
    /// Final coverage (percent).
    pub coverage: f64,
    /// Final penalty.
    pub penalty: f64,
    /// The frames, in order.
    pub frames: Vec<Frame>,
}

/// What a dataset records (stored in `info.json`); a resumed collection must match it.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Recording {
    /// Task name.
    pub task: String,
    /// Tissue name or "all".
    pub tissue: String,
    /// Dynamic episodes.
    pub dynamic: bool,
    /// Wrist image side.
    pub image_size: u32,
    /// Steps per episode.
    pub episode_steps: u32,
    /// Seed of episode 0 (episode i uses seed + i).
    pub seed: u64,
}

fn vec3_type() -> DataType {
    DataType::FixedSizeList(Arc::new(Field::new("item", DataType::Float32, false)), 3)
}

fn frame_schema() -> Arc<Schema> {
    Arc::new(Schema::new(vec![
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
    ]))
}

fn episode_schema() -> Arc<Schema> {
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

fn vec3_array(values: impl Iterator<Item = [f32; 3]>) -> ArrayRef {
    let flat: Vec<f32> = values.flatten().collect();
    let item = Arc::new(Field::new("item", DataType::Float32, false));
    Arc::new(FixedSizeListArray::try_new(item, 3, Arc::new(Float32Array::from(flat)), None).expect("3 values per row"))
}

/// Relative path of an episode's data file.
pub fn data_path(episode: usize) -> String {
    format!("data/chunk-{:03}/file-{:03}.parquet", episode / CHUNK_SIZE, episode % CHUNK_SIZE)
}

/// Writes `path` through `write` on a temporary file, then renames it into place.
fn atomic_write(
    path: &Path,
    write: impl FnOnce(std::fs::File) -> Result<(), DatasetError>,
) -> Result<(), DatasetError> {
    let dir = path.parent().expect("a file in a directory");
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let tmp = path.with_extension(format!("{}.tmp", path.extension().and_then(|e| e.to_str()).unwrap_or("")));
    write(std::fs::File::create(&tmp).map_err(io(&tmp))?)?;
    std::fs::rename(&tmp, path).map_err(io(path))
}

fn write_parquet(path: &Path, batch: RecordBatch) -> Result<(), DatasetError> {
    atomic_write(path, |file| {
        let mut w = ArrowWriter::try_new(file, batch.schema(), None).map_err(|e| invalid(path, e))?;
        w.write(&batch).map_err(|e| invalid(path, e))?;
        w.close().map_err(|e| invalid(path, e))?;
        Ok(())
    })
}

fn read_parquet(path: &Path) -> Result<Vec<RecordBatch>, DatasetError> {
    let file = std::fs::File::open(path).map_err(io(path))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .and_then(|b| b.build())
        .map_err(|e| invalid(path, format!("not a readable Parquet file: {e}")))?;
    reader.collect::<Result<Vec<_>, _>>().map_err(|e| invalid(path, e))
}

fn column<'a, T: 'static>(batch: &'a RecordBatch, name: &str, path: &Path) -> Result<&'a T, DatasetError> {
    batch
        .column_by_name(name)
        .and_then(|c| c.as_any().downcast_ref::<T>())
        .ok_or_else(|| invalid(path, format!("no column `{name}` of the expected type")))
}

/// Summary row of a finished episode.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeSummary {
    /// Episode index.
    pub index: usize,
    /// Frames.
    pub length: usize,
    /// Reset seed.
    pub seed: u64,
    /// Tissue model.
    pub tissue: String,
    /// Final score.
    pub score: f64,
    /// Final coverage.
    pub coverage: f64,
    /// Final penalty.
    pub penalty: f64,
}

/// A decoded frame: wrist RGB bytes and depth in metres (0 = invalid).
pub type DecodedFrame = (Vec<u8>, Vec<f32>);

/// A dataset directory being written or read.
pub struct Dataset {
    root: PathBuf,
    recording: Recording,
    episodes: Mutex<BTreeMap<usize, EpisodeSummary>>,
    /// Decoded frames, cached for training: (episode, frame) -> (rgb, depth in metres).
    cache: Mutex<HashMap<(usize, usize), Arc<DecodedFrame>>>,
    /// Per episode: state, action and reward of every frame, for `stats.json`.
    numbers: Mutex<HashMap<usize, Arc<Vec<[f64; 7]>>>>,
}

fn frame_numbers(frames: &[Frame]) -> Vec<[f64; 7]> {
    frames
        .iter()
        .map(|f| {
            let (s, a) = (f.state.map(f64::from), f.action.map(f64::from));
            [s[0], s[1], s[2], a[0], a[1], a[2], f.reward]
        })
        .collect()
}

impl Dataset {
    /// Opens `root` for (further) recording of `recording`: a new directory, or one that
    /// holds finished episodes of the same recording. Temporary leftovers of an interrupted run
    /// are removed; any other unexpected file is an error naming it.
    pub fn create_or_resume(root: &Path, recording: Recording) -> Result<Self, DatasetError> {
        if root.join("meta/info.json").exists() {
            check_files(root, true)?;
            let dataset = Self::open(root)?;
            if dataset.recording != recording {
                return Err(invalid(
                    &root.join("meta/info.json"),
                    format!("records {:?}, not the requested {:?}", dataset.recording, recording),
                ));
            }
            return Ok(dataset);
        }
        std::fs::create_dir_all(root).map_err(io(root))?;
        check_files(root, true)?;
        let dataset = Dataset {
            root: root.to_path_buf(),
            recording,
            episodes: Mutex::new(BTreeMap::new()),
            cache: Mutex::new(HashMap::new()),
            numbers: Mutex::new(HashMap::new()),
        };
        dataset.write_meta(&BTreeMap::new())?;
        Ok(dataset)
    }

    /// Opens an existing dataset and checks its files. Reading is passive: temporary files of
    /// a collection that may still be running are left alone.
    pub fn open(root: &Path) -> Result<Self, DatasetError> {
        check_files(root, false)?;
        let info_path = root.join("meta/info.json");
        let text = std::fs::read_to_string(&info_path).map_err(io(&info_path))?;
        let info: serde_json::Value = serde_json::from_str(&text).map_err(|e| invalid(&info_path, e))?;
        let recording: Recording = serde_json::from_value(info["tissuescan"].clone())
            .map_err(|e| invalid(&info_path, format!("no valid `tissuescan` recording: {e}")))?;
        let mut episodes = BTreeMap::new();
        let path = root.join(EPISODES_FILE);
        if path.exists() {
            for batch in read_parquet(&path)? {
                let idx = column::<Int64Array>(&batch, "episode_index", &path)?;
                let len = column::<Int64Array>(&batch, "length", &path)?;
                let seed = column::<Int64Array>(&batch, "seed", &path)?;
                let tissue = column::<StringArray>(&batch, "tissue", &path)?;
                let score = column::<Float64Array>(&batch, "score", &path)?;
                let coverage = column::<Float64Array>(&batch, "coverage", &path)?;
                let penalty = column::<Float64Array>(&batch, "penalty", &path)?;
                for r in 0..batch.num_rows() {
                    let s = EpisodeSummary {
                        index: idx.value(r) as usize,
                        length: len.value(r) as usize,
                        seed: seed.value(r) as u64,
                        tissue: tissue.value(r).to_string(),
                        score: score.value(r),
                        coverage: coverage.value(r),
                        penalty: penalty.value(r),
                    };
                    episodes.insert(s.index, s);
                }
            }
        }
        Ok(Dataset {
            root: root.to_path_buf(),
            recording,
            episodes: Mutex::new(episodes),
            cache: Mutex::new(HashMap::new()),
            numbers: Mutex::new(HashMap::new()),
        })
    }

    /// The recording settings.
    pub fn recording(&self) -> &Recording {
        &self.recording
    }

    /// Finished episodes, by index.
    pub fn episodes(&self) -> Vec<EpisodeSummary> {
        self.episodes.lock().unwrap().values().cloned().collect()
    }

    /// Indices in `0..n` not yet recorded.
    pub fn missing(&self, n: usize) -> Vec<usize> {
        let done = self.episodes.lock().unwrap();
        (0..n).filter(|i| !done.contains_key(i)).collect()
    }

    /// Writes one finished episode (its data file, then the episode table and metadata).
    pub fn add(&self, episode: &Episode) -> Result<(), DatasetError> {
        let n = episode.frames.len();
        let length = self.recording.episode_steps as usize;
        let base = (episode.index * length) as i64;
        let f = &episode.frames;
        let columns: Vec<ArrayRef> = vec![
            Arc::new(BinaryArray::from_iter_values(f.iter().map(|x| x.rgb_png.as_slice()))),
            Arc::new(BinaryArray::from_iter_values(f.iter().map(|x| x.depth_png.as_slice()))),
            vec3_array(f.iter().map(|x| x.state)),
            vec3_array(f.iter().map(|x| x.action)),
            Arc::new(Int64Array::from(vec![episode.index as i64; n])),
            Arc::new(Int64Array::from_iter_values(0..n as i64)),
            Arc::new(Float32Array::from_iter_values((0..n).map(|i| (i as f64 / FPS) as f32))),
            Arc::new(Float64Array::from_iter_values(f.iter().map(|x| x.reward))),
            Arc::new(BooleanArray::from(f.iter().map(|x| x.terminated || x.truncated).collect::<Vec<_>>())),
            Arc::new(BooleanArray::from(f.iter().map(|x| x.terminated).collect::<Vec<_>>())),
            Arc::new(BooleanArray::from(f.iter().map(|x| x.truncated).collect::<Vec<_>>())),
            Arc::new(Int64Array::from_iter_values(base..base + n as i64)),
            Arc::new(Int64Array::from(vec![0i64; n])),
        ];
        let path = self.root.join(data_path(episode.index));
        write_parquet(&path, RecordBatch::try_new(frame_schema(), columns).map_err(|e| invalid(&path, e))?)?;
        self.numbers.lock().unwrap().insert(episode.index, Arc::new(frame_numbers(&episode.frames)));
        let mut episodes = self.episodes.lock().unwrap();
        episodes.insert(
            episode.index,
            EpisodeSummary {
                index: episode.index,
                length: n,
                seed: episode.seed,
                tissue: episode.tissue.clone(),
                score: episode.score,
                coverage: episode.coverage,
                penalty: episode.penalty,
            },
        );
        self.write_meta(&episodes)
    }

    fn write_meta(&self, episodes: &BTreeMap<usize, EpisodeSummary>) -> Result<(), DatasetError> {
        let length = self.recording.episode_steps as i64;
        let rows: Vec<&EpisodeSummary> = episodes.values().collect();
        let i64s = |f: &dyn Fn(&EpisodeSummary) -> i64| {
            Arc::new(Int64Array::from_iter_values(rows.iter().map(|e| f(e)))) as ArrayRef
        };
        let f64s = |f: &dyn Fn(&EpisodeSummary) -> f64| {
            Arc::new(Float64Array::from_iter_values(rows.iter().map(|e| f(e)))) as ArrayRef
        };
        let columns = vec![
            i64s(&|e| e.index as i64),
            i64s(&|e| e.length as i64),
            i64s(&|e| e.seed as i64),
            Arc::new(StringArray::from_iter_values(rows.iter().map(|e| e.tissue.as_str()))) as ArrayRef,
            f64s(&|e| e.score),
            f64s(&|e| e.coverage),
            f64s(&|e| e.penalty),
            i64s(&|e| e.index as i64 * length),
            i64s(&|e| e.index as i64 * length + e.length as i64),
            i64s(&|e| (e.index / CHUNK_SIZE) as i64),
            i64s(&|e| (e.index % CHUNK_SIZE) as i64),
        ];
        let path = self.root.join(EPISODES_FILE);
        write_parquet(&path, RecordBatch::try_new(episode_schema(), columns).map_err(|e| invalid(&path, e))?)?;
        self.write_tasks()?;
        let n = self.recording.image_size;
        let total_frames: usize = rows.iter().map(|e| e.length).sum();
        let vec3 = |what: &str| serde_json::json!({"dtype": "float32", "shape": [3], "names": ["x", "y", "z"], "unit": "m", "description": what});
        let info = serde_json::json!({
            "codebase_version": "v3.0",
            "robot_type": "tissuescan-probe",
            "fps": FPS,
            "total_episodes": rows.len(),
            "total_frames": total_frames,
            "total_tasks": 1,
            "chunks_size": CHUNK_SIZE,
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "tasks": [{"task_index": 0, "task": self.recording.task}],
            "features": {
                "observation.images.wrist_rgb": {"dtype": "image", "shape": [n, n, 3], "names": ["height", "width", "channels"], "info": {"encoding": "png", "bit_depth": 8}},
                "observation.images.wrist_depth": {"dtype": "image", "shape": [n, n, 1], "names": ["height", "width", "channels"], "info": {"encoding": "png", "bit_depth": 16, "unit": "mm", "invalid": 0}},
                "observation.state": vec3("probe tip position"),
                "action": vec3("commanded next tip position"),
                "episode_index": {"dtype": "int64", "shape": [1]},
                "frame_index": {"dtype": "int64", "shape": [1]},
                "timestamp": {"dtype": "float32", "shape": [1], "unit": "s"},
                "next.reward": {"dtype": "float64", "shape": [1]},
                "next.done": {"dtype": "bool", "shape": [1]},
                "next.terminated": {"dtype": "bool", "shape": [1]},
                "next.truncated": {"dtype": "bool", "shape": [1]},
                "index": {"dtype": "int64", "shape": [1]},
                "task_index": {"dtype": "int64", "shape": [1]}
            },
            "tissuescan": self.recording,
        });
        let info_path = self.root.join("meta/info.json");
        atomic_write(&info_path, |mut file| {
            use std::io::Write;
            file.write_all(serde_json::to_string_pretty(&info).unwrap().as_bytes()).map_err(io(&info_path))
        })?;
        self.write_stats(&rows)
    }

    /// `meta/tasks.parquet` as pandas writes a frame with a string index (LeRobot's loader reads
    /// it with `pd.read_parquet` and looks tasks up by that index).
    fn write_tasks(&self) -> Result<(), DatasetError> {
        let pandas = serde_json::json!({
            "index_columns": ["__index_level_0__"],
            "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
            "columns": [
                {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
                {"name": null, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
            ],
            "creator": {"library": "tissuescan-mact", "version": env!("CARGO_PKG_VERSION")},
            "pandas_version": "2.2.0"
        });
        let schema = Schema::new(vec![
            Field::new("task_index", DataType::Int64, false),
            Field::new("__index_level_0__", DataType::Utf8, false),
        ])
        .with_metadata(std::collections::HashMap::from([("pandas".to_string(), pandas.to_string())]));
        let columns: Vec<ArrayRef> = vec![
            Arc::new(Int64Array::from(vec![0i64])),
            Arc::new(StringArray::from(vec![self.recording.task.as_str()])),
        ];
        let path = self.root.join(TASKS_FILE);
        write_parquet(&path, RecordBatch::try_new(Arc::new(schema), columns).map_err(|e| invalid(&path, e))?)
    }

    /// `meta/stats.json`: min, max, mean, std of state, action and reward over all frames.
    /// Each episode's numbers are kept in memory once known, so adding an episode does not
    /// re-read the others (episodes found on disk at a resume are read once).
    fn write_stats(&self, rows: &[&EpisodeSummary]) -> Result<(), DatasetError> {
        let mut values: BTreeMap<&str, Vec<Vec<f64>>> = BTreeMap::new();
        for e in rows {
            let known = self.numbers.lock().unwrap().get(&e.index).cloned();
            let numbers = match known {
                Some(n) => n,
                None => {
                    let n = Arc::new(frame_numbers(&self.read_episode_unlocked(e)?.frames));
                    self.numbers.lock().unwrap().insert(e.index, n.clone());
                    n
                }
            };
            for (name, range) in [("observation.state", 0..3), ("action", 3..6), ("next.reward", 6..7)] {
                let entry = values.entry(name).or_insert_with(|| vec![Vec::new(); range.len()]);
                for row in numbers.iter() {
                    for (k, i) in range.clone().enumerate() {
                        entry[k].push(row[i]);
                    }
                }
            }
        }
        let stats: serde_json::Map<String, serde_json::Value> = values
            .into_iter()
            .map(|(name, dims)| {
                let per = |f: &dyn Fn(&[f64]) -> f64| dims.iter().map(|d| f(d)).collect::<Vec<_>>();
                let mean = |d: &[f64]| d.iter().sum::<f64>() / d.len().max(1) as f64;
                let std = |d: &[f64]| {
                    let m = mean(d);
                    (d.iter().map(|x| (x - m).powi(2)).sum::<f64>() / d.len().max(1) as f64).sqrt()
                };
                let v = serde_json::json!({
                    "min": per(&|d| d.iter().copied().fold(f64::INFINITY, f64::min)),
                    "max": per(&|d| d.iter().copied().fold(f64::NEG_INFINITY, f64::max)),
                    "mean": per(&mean),
                    "std": per(&std),
                    "count": dims.first().map_or(0, |d| d.len()),
                });
                (name.to_string(), v)
            })
            .collect();
        let path = self.root.join("meta/stats.json");
        atomic_write(&path, |mut file| {
            use std::io::Write;
            file.write_all(serde_json::to_string_pretty(&stats).unwrap().as_bytes()).map_err(io(&path))
        })
    }

    /// Reads a whole episode back.
    pub fn read_episode(&self, index: usize) -> Result<Episode, DatasetError> {
        let summary = self
            .episodes
            .lock()
            .unwrap()
            .get(&index)
            .cloned()
            .ok_or_else(|| invalid(&self.root.join(EPISODES_FILE), format!("no episode {index}")))?;
        self.read_episode_unlocked(&summary)
    }

    /// Reads the episode `summary` describes (no lock on the episode table taken).
    fn read_episode_unlocked(&self, summary: &EpisodeSummary) -> Result<Episode, DatasetError> {
        let index = summary.index;
        let path = self.root.join(data_path(index));
        let mut frames = Vec::new();
        for batch in read_parquet(&path)? {
            let rgb = column::<BinaryArray>(&batch, "observation.images.wrist_rgb", &path)?;
            let depth = column::<BinaryArray>(&batch, "observation.images.wrist_depth", &path)?;
            let vec3 = |name: &str, r: usize| -> Result<[f32; 3], DatasetError> {
                let list = column::<FixedSizeListArray>(&batch, name, &path)?;
                let v = list.value(r);
                let v = v.as_any().downcast_ref::<Float32Array>().ok_or_else(|| invalid(&path, "bad vector column"))?;
                Ok([v.value(0), v.value(1), v.value(2)])
            };
            let reward = column::<Float64Array>(&batch, "next.reward", &path)?;
            let terminated = column::<BooleanArray>(&batch, "next.terminated", &path)?;
            let truncated = column::<BooleanArray>(&batch, "next.truncated", &path)?;
            for r in 0..batch.num_rows() {
                frames.push(Frame {
                    rgb_png: rgb.value(r).to_vec(),
                    depth_png: depth.value(r).to_vec(),
                    state: vec3("observation.state", r)?,
                    action: vec3("action", r)?,
                    reward: reward.value(r),
                    terminated: terminated.value(r),
                    truncated: truncated.value(r),
                });
            }
        }
        if frames.len() != summary.length {
            return Err(invalid(&path, format!("{} frames, the episode table says {}", frames.len(), summary.length)));
        }
        Ok(Episode {
            index,
            seed: summary.seed,
            tissue: summary.tissue.clone(),
            score: summary.score,
            coverage: summary.coverage,
            penalty: summary.penalty,
            frames,
        })
    }

    /// A decoded frame (RGB bytes, depth in metres), cached in memory after the first use.
    pub fn decoded_frame(&self, episode: usize, frame: usize) -> Result<Arc<DecodedFrame>, DatasetError> {
        if let Some(hit) = self.cache.lock().unwrap().get(&(episode, frame)) {
            return Ok(hit.clone());
        }
        let e = self.read_episode(episode)?;
        let path = self.root.join(data_path(episode));
        let mut cache = self.cache.lock().unwrap();
        for (i, f) in e.frames.iter().enumerate() {
            let rgb = decode_png(&f.rgb_png).map_err(|e| invalid(&path, e))?.data;
            let depth = decode_png(&f.depth_png).map_err(|e| invalid(&path, e))?.data;
            let depth = depth.chunks_exact(2).map(|b| u16::from_be_bytes([b[0], b[1]]) as f32 / 1000.0).collect();
            cache.insert((episode, i), Arc::new((rgb, depth)));
        }
        cache.get(&(episode, frame)).cloned().ok_or_else(|| invalid(&path, format!("no frame {frame}")))
    }
}

/// Every file under `root` must belong to the format; `*.tmp` leftovers of an interrupted write
/// are removed when `clean` is set.
fn check_files(root: &Path, clean: bool) -> Result<(), DatasetError> {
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
        if !(is_data
            || rel == "meta/info.json"
            || rel == "meta/stats.json"
            || rel == EPISODES_FILE
            || rel == TASKS_FILE)
        {
            return Err(invalid(&path, "not part of a TissueScan dataset (foreign file)"));
        }
    }
    Ok(())
}
