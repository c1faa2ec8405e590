//! The dataset's metadata, LeRobot v3's `meta/` folder: the episode table, `tasks.parquet`,
//! `info.json` (the feature table and the recording settings) and `stats.json`. This module is
//! the one writer and the one reader of these files.

use super::episode::{EpisodeSummary, Frame, Recording};
use super::error::{DatasetError, invalid, io};
use super::layout::{
    CHUNK_SIZE, EPISODES_FILE, INFO_FILE, LABEL_COLUMNS, STATS_FILE, TASKS_FILE, episode_schema, write_parquet,
};
use arrow_array::{ArrayRef, Float64Array, Int64Array, RecordBatch, StringArray};
use arrow_schema::{DataType, Field, Schema};
use std::path::Path;
use std::sync::Arc;

/// Recording rate (the paper's 4 Hz).
pub const FPS: f64 = 4.0;

/// State (3), action (3) and reward of each frame: what `stats.json` summarises.
pub type FrameNumbers = [f64; 7];

/// The numbers of `frames` for `stats.json`.
pub fn frame_numbers(frames: &[Frame]) -> Vec<FrameNumbers> {
    frames
        .iter()
        .map(|f| {
            let (s, a) = (f.state.map(f64::from), f.action.map(f64::from));
            [s[0], s[1], s[2], a[0], a[1], a[2], f.reward]
        })
        .collect()
}

/// Rewrites the episode table, `tasks.parquet` and `info.json` for the finished `rows`.
pub fn write(root: &Path, recording: &Recording, rows: &[&EpisodeSummary]) -> Result<(), DatasetError> {
    write_episode_table(root, recording, rows)?;
    write_tasks(root, &recording.task)?;
    write_info(root, recording, rows)
}

fn write_episode_table(root: &Path, recording: &Recording, rows: &[&EpisodeSummary]) -> Result<(), DatasetError> {
    let length = recording.episode_steps as i64;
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
    let path = root.join(EPISODES_FILE);
    write_parquet(&path, RecordBatch::try_new(episode_schema(), columns).map_err(|e| invalid(&path, e))?)
}

/// `meta/tasks.parquet` as pandas writes a frame with a string index (LeRobot's loader reads
/// it with `pd.read_parquet` and looks tasks up by that index).
fn write_tasks(root: &Path, task: &str) -> Result<(), DatasetError> {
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
    let columns: Vec<ArrayRef> = vec![Arc::new(Int64Array::from(vec![0i64])), Arc::new(StringArray::from(vec![task]))];
    let path = root.join(TASKS_FILE);
    write_parquet(&path, RecordBatch::try_new(Arc::new(schema), columns).map_err(|e| invalid(&path, e))?)
}

/// The feature table of `info.json` for wrist images of side `n` (and, for interactive
/// imitation, chunk labels of `chunk` targets).
fn features(n: u32, chunk: u32) -> serde_json::Value {
    let vec3 = |what: &str| serde_json::json!({"dtype": "float32", "shape": [3], "names": ["x", "y", "z"], "unit": "m", "description": what});
    let mut table = serde_json::json!({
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
    });
    if chunk > 0 {
        let [label, executed, expert_acted, round] = LABEL_COLUMNS;
        table[label] = serde_json::json!({"dtype": "float32", "shape": [chunk, 3], "names": ["step", "xyz"], "unit": "m",
            "description": "the scripted expert's next tip targets from this state if it took over (the chunk label)"});
        table[executed] = vec3("commanded next tip position (the policy's or the expert's)");
        table[expert_acted] = serde_json::json!({"dtype": "bool", "shape": [1], "description": "the expert acted at this step (beta-mixture)"});
        table[round] =
            serde_json::json!({"dtype": "int64", "shape": [1], "description": "DAgger round that recorded the frame"});
        table["action"]["description"] =
            "the expert's next tip target from this state (first of action.expert_chunk)".into();
    }
    table
}

fn write_info(root: &Path, recording: &Recording, rows: &[&EpisodeSummary]) -> Result<(), DatasetError> {
    let total_frames: usize = rows.iter().map(|e| e.length).sum();
    let info = serde_json::json!({
        "codebase_version": "v3.0",
        "robot_type": "tissuescan-probe",
        "fps": FPS,
        "total_episodes": rows.len(),
        "total_frames": total_frames,
        "total_tasks": 1,
        "chunks_size": CHUNK_SIZE,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "tasks": [{"task_index": 0, "task": recording.task}],
        "features": features(recording.image_size, recording.chunk),
        "tissuescan": recording,
    });
    write_json(&root.join(INFO_FILE), &info)
}

fn write_json(path: &Path, value: &serde_json::Value) -> Result<(), DatasetError> {
    let text = serde_json::to_string_pretty(value).expect("JSON values serialise");
    crate::files::atomic_write(path, text.as_bytes()).map_err(io(path))
}

fn read_info(root: &Path) -> Result<serde_json::Value, DatasetError> {
    let path = root.join(INFO_FILE);
    let text = std::fs::read_to_string(&path).map_err(io(&path))?;
    serde_json::from_str(&text).map_err(|e| invalid(&path, e))
}

/// The recording settings `info.json` holds.
pub fn read_recording(root: &Path) -> Result<Recording, DatasetError> {
    serde_json::from_value(read_info(root)?["tissuescan"].clone())
        .map_err(|e| invalid(&root.join(INFO_FILE), format!("no valid `tissuescan` recording: {e}")))
}

/// One entry of the feature table, as `mact dataset info` prints it.
#[derive(Clone, Debug, PartialEq)]
pub struct Feature {
    /// Feature name (`observation.state`, ...).
    pub name: String,
    /// Shape.
    pub shape: Vec<u64>,
    /// Stored type (`image`, `float32`, ...).
    pub dtype: String,
    /// Unit and encoding, where the table says.
    pub detail: String,
}

/// The observation and action features of the dataset's `info.json`: observations by name, then
/// the action.
pub fn read_features(root: &Path) -> Result<Vec<Feature>, DatasetError> {
    let path = root.join(INFO_FILE);
    let info = read_info(root)?;
    let table = info["features"].as_object().ok_or_else(|| invalid(&path, "no `features` table"))?;
    let mut out = Vec::new();
    for (name, f) in table.iter().filter(|(n, _)| n.starts_with("observation.") || *n == "action") {
        let bad = || invalid(&path, format!("feature `{name}` has no `dtype` and `shape`"));
        let dtype = f["dtype"].as_str().ok_or_else(bad)?.to_string();
        let shape = f["shape"].as_array().ok_or_else(bad)?.iter().filter_map(|v| v.as_u64()).collect();
        let detail = [f["info"]["encoding"].as_str().map(|e| e.to_uppercase()), f["unit"].as_str().map(String::from)]
            .into_iter()
            .flatten()
            .chain(f["info"]["bit_depth"].as_u64().map(|b| format!("{b}-bit")))
            .chain(f["info"]["unit"].as_str().map(String::from))
            .collect::<Vec<_>>()
            .join(", ");
        out.push(Feature { name: name.clone(), shape, dtype, detail });
    }
    out.sort_by_key(|f| (f.name == "action", f.name.clone()));
    Ok(out)
}

/// One feature's statistics in `stats.json`, per dimension.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FeatureStats {
    /// Smallest value.
    pub min: Vec<f64>,
    /// Largest value.
    pub max: Vec<f64>,
    /// Mean.
    pub mean: Vec<f64>,
    /// Standard deviation (population).
    pub std: Vec<f64>,
    /// Frames counted.
    pub count: usize,
}

impl FeatureStats {
    /// The statistics of `dims` (one list of values per dimension).
    fn of(dims: &[Vec<f64>]) -> FeatureStats {
        let per = |f: &dyn Fn(&[f64]) -> f64| dims.iter().map(|d| f(d)).collect::<Vec<_>>();
        let mean = |d: &[f64]| d.iter().sum::<f64>() / d.len().max(1) as f64;
        let std = |d: &[f64]| {
            let m = mean(d);
            (d.iter().map(|x| (x - m).powi(2)).sum::<f64>() / d.len().max(1) as f64).sqrt()
        };
        FeatureStats {
            min: per(&|d| d.iter().copied().fold(f64::INFINITY, f64::min)),
            max: per(&|d| d.iter().copied().fold(f64::NEG_INFINITY, f64::max)),
            mean: per(&mean),
            std: per(&std),
            count: dims.first().map_or(0, |d| d.len()),
        }
    }
}

/// `meta/stats.json`, in LeRobot's layout: statistics of state, action and reward over the
/// frames of every episode.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Stats {
    /// The tip position (m).
    #[serde(rename = "observation.state")]
    pub state: FeatureStats,
    /// The commanded tip position (m).
    pub action: FeatureStats,
    /// The reward.
    #[serde(rename = "next.reward")]
    pub reward: FeatureStats,
}

/// Writes `meta/stats.json` over the frames of every episode given.
pub fn write_stats<'a>(root: &Path, episodes: impl Iterator<Item = &'a [FrameNumbers]>) -> Result<(), DatasetError> {
    let mut dims = vec![Vec::new(); 7];
    for numbers in episodes {
        for row in numbers {
            for (values, &v) in dims.iter_mut().zip(row) {
                values.push(v);
            }
        }
    }
    let stats = Stats {
        state: FeatureStats::of(&dims[0..3]),
        action: FeatureStats::of(&dims[3..6]),
        reward: FeatureStats::of(&dims[6..7]),
    };
    write_json(&root.join(STATS_FILE), &serde_json::to_value(&stats).expect("stats serialise"))
}

/// Reads `meta/stats.json`; the error names the file.
pub fn read_stats(root: &Path) -> Result<Stats, DatasetError> {
    let path = root.join(STATS_FILE);
    let text = std::fs::read_to_string(&path).map_err(io(&path))?;
    let stats: Stats = serde_json::from_str(&text).map_err(|e| invalid(&path, e))?;
    if stats.state.mean.len() != 3 || stats.state.std.len() != 3 {
        return Err(invalid(&path, "`observation.state` does not have 3 dimensions"));
    }
    Ok(stats)
}

/// A fingerprint of what the dataset holds: its episode table and `info.json` (both rewritten
/// with every added episode), for caches of its decoded frames.
pub fn content_fingerprint(root: &Path) -> Result<String, DatasetError> {
    let mut parts = Vec::new();
    for rel in [INFO_FILE, EPISODES_FILE] {
        let path = root.join(rel);
        let bytes = std::fs::read(&path).map_err(io(&path))?;
        parts.push(format!("{rel}={}:{:016x}", bytes.len(), crate::files::fnv1a(&bytes)));
    }
    Ok(parts.join(";"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_feature_table_reads_back_from_info_json() {
        let root = std::env::temp_dir().join(format!("mact-meta-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let recording = Recording {
            task: "raster".into(),
            tissue: "liver".into(),
            dynamic: false,
            image_size: 96,
            episode_steps: 150,
            seed: 0,
            chunk: 0,
            action_noise: 0.0,
        };
        write_info(&root, &recording, &[]).unwrap();
        assert_eq!(read_recording(&root).unwrap(), recording);
        let features = read_features(&root).unwrap();
        let names: Vec<&str> = features.iter().map(|f| f.name.as_str()).collect();
        assert_eq!(
            names,
            ["observation.images.wrist_depth", "observation.images.wrist_rgb", "observation.state", "action"]
        );
        assert_eq!(features[0].shape, [96, 96, 1]);
        assert_eq!(features[0].detail, "PNG, 16-bit, mm");
        assert_eq!((features[2].dtype.as_str(), features[2].detail.as_str()), ("float32", "m"));
        // What `dataset info` prints comes from the file, not from a copy of the table.
        let path = root.join(INFO_FILE);
        let edited = std::fs::read_to_string(&path).unwrap().replace("\"bit_depth\": 16", "\"bit_depth\": 12");
        std::fs::write(&path, edited).unwrap();
        assert_eq!(read_features(&root).unwrap()[0].detail, "PNG, 12-bit, mm");
        std::fs::remove_dir_all(&root).unwrap();
    }
}
