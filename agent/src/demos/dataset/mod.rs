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

mod episode;
mod error;
mod layout;
pub mod meta;

pub use episode::{ChunkLabel, Episode, EpisodeSummary, Frame, Recording};
pub use error::DatasetError;
pub use layout::data_path;

use arrow_array::{
    Array, ArrayRef, BinaryArray, BooleanArray, FixedSizeListArray, Float32Array, Float64Array, Int64Array,
    RecordBatch, StringArray,
};
use error::{invalid, io};
use layout::{
    EPISODES_FILE, INFO_FILE, LABEL_COLUMNS, check_files, chunk_array, column, frame_schema, read_parquet, vec3_array,
    write_parquet,
};
use meta::{FPS, FrameNumbers, frame_numbers};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use tissue_scan_core::image_io::decode_png;

/// A decoded frame: wrist RGB bytes and depth in metres (0 = invalid).
pub type DecodedFrame = (Vec<u8>, Vec<f32>);

/// The first episode of the datasets at `dirs` whose seed lies in `seeds`, with its dataset
/// (seed ranges of validation, evaluation and DAgger must not reuse a demonstration's).
pub fn episode_with_seed_in(
    dirs: &[PathBuf],
    seeds: &std::ops::Range<u64>,
) -> Result<Option<(PathBuf, EpisodeSummary)>, DatasetError> {
    for dir in dirs {
        if let Some(e) = Dataset::open(dir)?.episodes().into_iter().find(|e| seeds.contains(&e.seed)) {
            return Ok(Some((dir.clone(), e)));
        }
    }
    Ok(None)
}

/// Refuses `seeds` (the range flag `flag` = `first` gives, used for `what`) when a dataset in
/// `dirs` already holds an episode of one of them, naming the flag, the seed and the episode.
pub fn check_seeds_unused(
    flag: &str,
    first: u64,
    what: &str,
    seeds: &std::ops::Range<u64>,
    dirs: &[PathBuf],
) -> Result<(), String> {
    match episode_with_seed_in(dirs, seeds).map_err(|e| e.to_string())? {
        Some((dir, e)) => Err(format!(
            "invalid `{flag}` {first}: {what} seeds {}..{} include seed {} of {}'s episode {}",
            seeds.start,
            seeds.end,
            e.seed,
            dir.display(),
            e.index
        )),
        None => Ok(()),
    }
}

/// A dataset directory being written or read.
pub struct Dataset {
    root: PathBuf,
    recording: Recording,
    episodes: Mutex<BTreeMap<usize, EpisodeSummary>>,
    /// Decoded frames, cached for training: (episode, frame) -> (rgb, depth in metres).
    cache: Mutex<HashMap<(usize, usize), Arc<DecodedFrame>>>,
    /// Per episode: state, action and reward of every frame, for `stats.json`.
    numbers: Mutex<HashMap<usize, Arc<Vec<FrameNumbers>>>>,
}

impl Dataset {
    /// Opens `root` for (further) recording of `recording`: a new directory, or one that
    /// holds finished episodes of the same recording. Temporary leftovers of an interrupted run
    /// are removed; any other unexpected file is an error naming it.
    pub fn create_or_resume(root: &Path, recording: Recording) -> Result<Self, DatasetError> {
        if root.join(INFO_FILE).exists() {
            check_files(root, true)?;
            let dataset = Self::open(root)?;
            if dataset.recording != recording {
                return Err(invalid(
                    &root.join(INFO_FILE),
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
        let recording = meta::read_recording(root)?;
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
        let path = self.root.join(data_path(episode.index));
        let chunk = self.recording.chunk;
        let labels: Vec<&ChunkLabel> = f.iter().filter_map(|x| x.label.as_ref()).collect();
        let labelled = chunk > 0;
        if (labelled && (labels.len() != n || labels.iter().any(|l| l.chunk.len() != chunk as usize)))
            || (!labelled && !labels.is_empty())
        {
            return Err(invalid(
                &path,
                format!("episode {}: every frame needs a chunk label of {chunk} targets, or none", episode.index),
            ));
        }
        let mut columns: Vec<ArrayRef> = vec![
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
        if labelled {
            let chunks: Vec<&[[f32; 3]]> = labels.iter().map(|l| l.chunk.as_slice()).collect();
            columns.extend([
                chunk_array(&chunks, chunk as usize),
                vec3_array(labels.iter().map(|l| l.executed)),
                Arc::new(BooleanArray::from(labels.iter().map(|l| l.expert_acted).collect::<Vec<_>>())) as ArrayRef,
                Arc::new(Int64Array::from_iter_values(labels.iter().map(|l| l.round as i64))),
            ]);
        }
        let schema = frame_schema(chunk);
        write_parquet(&path, RecordBatch::try_new(schema, columns).map_err(|e| invalid(&path, e))?)?;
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

    /// Rewrites the metadata for the finished `episodes`: the episode table, tasks, `info.json`
    /// and `stats.json`. Each episode's numbers are kept in memory once known, so adding an
    /// episode does not re-read the others (episodes found on disk at a resume are read once).
    fn write_meta(&self, episodes: &BTreeMap<usize, EpisodeSummary>) -> Result<(), DatasetError> {
        let rows: Vec<&EpisodeSummary> = episodes.values().collect();
        meta::write(&self.root, &self.recording, &rows)?;
        let mut numbers = Vec::with_capacity(rows.len());
        for e in &rows {
            let known = self.numbers.lock().unwrap().get(&e.index).cloned();
            numbers.push(match known {
                Some(n) => n,
                None => {
                    let n = Arc::new(frame_numbers(&self.read_episode_unlocked(e)?.frames));
                    self.numbers.lock().unwrap().insert(e.index, n.clone());
                    n
                }
            });
        }
        meta::write_stats(&self.root, numbers.iter().map(|n| n.as_slice()))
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
            let label = |r: usize| -> Result<Option<ChunkLabel>, DatasetError> {
                if self.recording.chunk == 0 {
                    return Ok(None);
                }
                let [chunk, executed, expert_acted, round] = LABEL_COLUMNS;
                let rows = column::<FixedSizeListArray>(&batch, chunk, &path)?.value(r);
                let rows = rows
                    .as_any()
                    .downcast_ref::<FixedSizeListArray>()
                    .ok_or_else(|| invalid(&path, "bad chunk column"))?;
                let chunk = (0..rows.len())
                    .map(|i| {
                        let v = rows.value(i);
                        let v = v
                            .as_any()
                            .downcast_ref::<Float32Array>()
                            .ok_or_else(|| invalid(&path, "bad chunk column"))?;
                        Ok([v.value(0), v.value(1), v.value(2)])
                    })
                    .collect::<Result<Vec<_>, DatasetError>>()?;
                Ok(Some(ChunkLabel {
                    chunk,
                    executed: vec3(executed, r)?,
                    expert_acted: column::<BooleanArray>(&batch, expert_acted, &path)?.value(r),
                    round: column::<Int64Array>(&batch, round, &path)?.value(r) as u32,
                }))
            };
            for r in 0..batch.num_rows() {
                frames.push(Frame {
                    rgb_png: rgb.value(r).to_vec(),
                    depth_png: depth.value(r).to_vec(),
                    state: vec3("observation.state", r)?,
                    action: vec3("action", r)?,
                    reward: reward.value(r),
                    terminated: terminated.value(r),
                    truncated: truncated.value(r),
                    label: label(r)?,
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
