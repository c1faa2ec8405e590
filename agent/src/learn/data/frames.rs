//! The recorded frames in memory: every frame of the datasets is decoded once, resized to the
//! model's image size and held as bytes ([`FrameStore`]; a cache file beside each dataset keeps
//! the decoded frames across runs and is rebuilt when the dataset changes).

use super::pixels::{resize_depth_mm, resize_rgb};
use crate::demos::dataset::meta::content_fingerprint;
use crate::demos::dataset::{Dataset, DatasetError};
use std::collections::HashMap;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use tissue_scan_core::image_io::decode_png;
use tissue_scan_core::rng::Rng;

/// Errors while preparing data; each names the file.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// The dataset itself.
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    /// A cache file.
    #[error("{path}: {reason}")]
    File {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        reason: String,
    },
}

pub(super) fn file_error(path: &Path, reason: impl std::fmt::Display) -> DataError {
    DataError::File { path: path.to_path_buf(), reason: reason.to_string() }
}

/// The frames of one episode at the model's image size.
pub struct EpisodeFrames {
    /// `len * S * S * 3` RGB bytes.
    pub rgb: Vec<u8>,
    /// `len * S * S` depth, millimetres (0 = invalid).
    pub depth: Vec<u16>,
    /// Tip position per frame (m).
    pub state: Vec<[f32; 3]>,
    /// Commanded next tip position per frame (m).
    pub action: Vec<[f32; 3]>,
    /// Interactive imitation: per frame, the expert's next `chunk` targets from that
    /// state (`len * chunk`, frame-major); empty in demonstrations.
    pub labels: Vec<[f32; 3]>,
    /// Targets per frame in `labels` (0: none).
    pub chunk: usize,
    /// The steps training windows end at, ascending: every frame unless idle ones were dropped
    /// ([`FrameStore::drop_idle_frames`]); a dropped frame stays in the episode as history.
    pub steps: Vec<usize>,
}

impl EpisodeFrames {
    /// Frames.
    pub fn len(&self) -> usize {
        self.state.len()
    }

    /// No frames.
    pub fn is_empty(&self) -> bool {
        self.state.is_empty()
    }

    /// The target `i` steps after frame `t` and whether it is real: the expert's own label
    /// where the frame has one, else the recorded action `t + i` (past the end: the last one,
    /// not real).
    pub fn target(&self, t: usize, i: usize) -> ([f32; 3], bool) {
        if i < self.chunk {
            return (self.labels[t * self.chunk + i], true);
        }
        (self.action[(t + i).min(self.len() - 1)], t + i < self.len())
    }
}

/// Every episode of one or more datasets, decoded and resized.
pub struct FrameStore {
    /// Image side.
    pub size: usize,
    /// Side the datasets were recorded at.
    pub source_size: usize,
    /// Episodes in dataset order.
    pub episodes: Vec<EpisodeFrames>,
}

const CACHE_MAGIC: &[u8] = b"MACT-FRAMES-3\n";

/// A fingerprint of a dataset's content at the requested size.
fn fingerprint(root: &Path, size: usize) -> Result<String, DataError> {
    Ok(format!("size={size};{}", content_fingerprint(root)?))
}

/// Where the decoded frames of dataset `root` at side `size` are cached: a file beside it.
pub fn cache_path(root: &Path, size: usize) -> PathBuf {
    let name = root.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "dataset".into());
    root.with_file_name(format!(".{name}.mact-{size}px.cache"))
}

fn decode_episode(dataset: &Dataset, index: usize, size: usize, root: &Path) -> Result<EpisodeFrames, DataError> {
    let episode = dataset.read_episode(index)?;
    let from = dataset.recording().image_size as usize;
    let n = episode.frames.len();
    let mut out = EpisodeFrames {
        rgb: Vec::with_capacity(n * size * size * 3),
        depth: Vec::with_capacity(n * size * size),
        state: Vec::with_capacity(n),
        action: Vec::with_capacity(n),
        labels: Vec::new(),
        chunk: dataset.recording().chunk as usize,
        steps: (0..n).collect(),
    };
    for f in &episode.frames {
        let rgb = decode_png(&f.rgb_png).map_err(|e| file_error(root, e))?;
        let depth = decode_png(&f.depth_png).map_err(|e| file_error(root, e))?;
        let sides = [rgb.width, rgb.height, depth.width, depth.height].map(|v| v as usize);
        if sides != [from; 4] || rgb.data.len() != from * from * 3 || depth.data.len() != from * from * 2 {
            return Err(file_error(root, format!("episode {index}: a frame is not {from}x{from} RGB + 16-bit depth")));
        }
        let (rgb, depth) = (rgb.data, depth.data);
        let depth: Vec<u16> = depth.chunks_exact(2).map(|b| u16::from_be_bytes([b[0], b[1]])).collect();
        out.rgb.extend(resize_rgb(&rgb, from, size));
        out.depth.extend(resize_depth_mm(&depth, from, size));
        out.state.push(f.state);
        out.action.push(f.action);
        out.labels.extend(f.label.iter().flat_map(|l| l.chunk.iter().copied()));
    }
    Ok(out)
}

fn write_cache(path: &Path, key: &str, episodes: &[EpisodeFrames]) -> std::io::Result<()> {
    crate::files::write_atomically(path, |file| {
        let mut w = std::io::BufWriter::new(file);
        w.write_all(CACHE_MAGIC)?;
        let lengths: Vec<usize> = episodes.iter().map(|e| e.len()).collect();
        let chunks: Vec<usize> = episodes.iter().map(|e| e.chunk).collect();
        let header = serde_json::json!({"key": key, "lengths": lengths, "chunks": chunks}).to_string();
        w.write_all(header.as_bytes())?;
        w.write_all(b"\n")?;
        for e in episodes {
            w.write_all(&e.rgb)?;
            for d in &e.depth {
                w.write_all(&d.to_le_bytes())?;
            }
            for v in e.state.iter().chain(&e.action).chain(&e.labels).flatten() {
                w.write_all(&v.to_le_bytes())?;
            }
        }
        w.flush()
    })
}

/// The cached episodes, if the cache exists and matches `key`.
fn read_cache(path: &Path, key: &str, size: usize) -> Option<Vec<EpisodeFrames>> {
    let mut bytes = Vec::new();
    std::fs::File::open(path).ok()?.read_to_end(&mut bytes).ok()?;
    let rest = bytes.strip_prefix(CACHE_MAGIC)?;
    let newline = rest.iter().position(|&b| b == b'\n')?;
    let header: serde_json::Value = serde_json::from_slice(&rest[..newline]).ok()?;
    if header["key"].as_str()? != key {
        return None;
    }
    let lengths: Vec<usize> = serde_json::from_value(header["lengths"].clone()).ok()?;
    let chunks: Vec<usize> = serde_json::from_value(header["chunks"].clone()).ok()?;
    let mut at = newline + 1;
    let mut take = |n: usize| -> Option<&[u8]> {
        let s = rest.get(at..at + n)?;
        at += n;
        Some(s)
    };
    let mut episodes = Vec::new();
    let floats = |b: &[u8]| -> Vec<[f32; 3]> {
        let v: Vec<f32> = b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
    };
    for (n, chunk) in lengths.into_iter().zip(chunks) {
        let rgb = take(n * size * size * 3)?.to_vec();
        let depth = take(n * size * size * 2)?.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect();
        let state = floats(take(n * 12)?);
        let action = floats(take(n * 12)?);
        let labels = floats(take(n * chunk * 12)?);
        episodes.push(EpisodeFrames { rgb, depth, state, action, labels, chunk, steps: (0..n).collect() });
    }
    Some(episodes)
}

impl FrameStore {
    /// Decodes (or reads from the cache) every episode of the datasets at `roots`, resized to
    /// `size`. All datasets must share one recorded image size.
    pub fn load(roots: &[PathBuf], size: usize, progress: bool) -> Result<Self, DataError> {
        let mut episodes = Vec::new();
        let mut source_size = None;
        for root in roots {
            let dataset = Dataset::open(root)?;
            let from = dataset.recording().image_size as usize;
            if *source_size.get_or_insert(from) != from {
                return Err(file_error(
                    root,
                    format!("recorded at {from} px, the other datasets at {} px", source_size.unwrap()),
                ));
            }
            if dataset.episodes().is_empty() {
                return Err(file_error(root, "holds no finished episode"));
            }
            let key = fingerprint(root, size)?;
            let cache = cache_path(root, size);
            if let Some(cached) = read_cache(&cache, &key, size) {
                episodes.extend(cached);
                continue;
            }
            let indices: Vec<usize> = dataset.episodes().iter().map(|e| e.index).collect();
            let bar = crate::progress::bar(indices.len() as u64, "decoding", progress);
            bar.set_message(root.display().to_string());
            let next = std::sync::atomic::AtomicUsize::new(0);
            let decoded = std::sync::Mutex::new(HashMap::new());
            let workers = std::thread::available_parallelism().map_or(2, |n| n.get());
            std::thread::scope(|s| {
                let handles: Vec<_> = (0..workers)
                    .map(|_| {
                        s.spawn(|| -> Result<(), DataError> {
                            loop {
                                let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                                let Some(&index) = indices.get(i) else { return Ok(()) };
                                let e = decode_episode(&dataset, index, size, root)?;
                                decoded.lock().unwrap().insert(i, e);
                                bar.inc(1);
                            }
                        })
                    })
                    .collect();
                handles.into_iter().try_for_each(|h| h.join().expect("decoder thread"))
            })?;
            bar.finish_and_clear();
            let mut decoded = decoded.into_inner().unwrap();
            let mine: Vec<EpisodeFrames> = (0..indices.len()).map(|i| decoded.remove(&i).expect("decoded")).collect();
            write_cache(&cache, &key, &mine).map_err(|e| file_error(&cache, e))?;
            episodes.extend(mine);
        }
        Ok(FrameStore { size, source_size: source_size.unwrap_or(size), episodes })
    }

    /// Random frames along a straight tip path (5 mm steps in x), for benchmarks and tests that
    /// need real shapes but no recording.
    pub fn synthetic(size: usize, episodes: usize, len: usize, seed: u64) -> Self {
        let mut rng = Rng::new(seed);
        let episodes = (0..episodes)
            .map(|_| EpisodeFrames {
                rgb: (0..len * size * size * 3).map(|_| rng.below(256) as u8).collect(),
                depth: (0..len * size * size).map(|_| 70 + rng.below(230) as u16).collect(),
                state: (0..len).map(|t| [t as f32 * 0.005, 0.01, 0.05]).collect(),
                action: (0..len).map(|t| [(t + 1) as f32 * 0.005, 0.012, 0.049]).collect(),
                labels: Vec::new(),
                chunk: 0,
                steps: (0..len).collect(),
            })
            .collect();
        FrameStore { size, source_size: size, episodes }
    }

    /// Frames in all episodes.
    pub fn frames(&self) -> usize {
        self.episodes.iter().map(|e| e.len()).sum()
    }

    /// Frames that training windows end at.
    pub fn trained_frames(&self) -> usize {
        self.episodes.iter().map(|e| e.steps.len()).sum()
    }

    /// Trains on no frame whose `chunk` targets keep the tip still (all within [`IDLE_MM`] of
    /// it), and drops each episode's tail of such frames. The expert stays where its plan ended
    /// for the rest of the episode (on contour/1, 45 of 100 frames), and a still probe at the
    /// start of the loop looks like one at its end: trained on those frames, a policy that pauses
    /// once stays. In a demonstration they are the tail; in a DAgger rollout the policy's own
    /// steps move the probe after the expert has finished and its labels bring it back, so
    /// still labels lie between moving ones (a third of contour/1's DAgger frames), and those
    /// stay in the episode as history only. An episode that never moves is left empty (never
    /// sampled), so episode indices hold. Returns the frames no longer trained on.
    pub fn drop_idle_frames(&mut self, chunk: usize) -> usize {
        let before = self.trained_frames();
        let s = self.size * self.size;
        for e in &mut self.episodes {
            let moves = |t: usize| {
                (0..chunk).any(|i| {
                    let (target, real) = e.target(t, i);
                    let tip = e.state[t];
                    real && (0..3).map(|a| (target[a] - tip[a]).powi(2)).sum::<f32>().sqrt() * 1000.0 > IDLE_MM
                })
            };
            let steps: Vec<usize> = e.steps.iter().copied().filter(|&t| moves(t)).collect();
            let len = steps.last().map_or(0, |&t| t + 1);
            e.rgb.truncate(len * s * 3);
            if !e.depth.is_empty() {
                e.depth.truncate(len * s);
            }
            e.state.truncate(len);
            e.action.truncate(len);
            e.labels.truncate(len * e.chunk);
            e.steps = steps;
        }
        before - self.trained_frames()
    }
}

/// A chunk whose targets all lie within this many millimetres of the tip keeps it still.
pub const IDLE_MM: f32 = 1.0;

#[cfg(test)]
mod tests {
    use super::*;

    /// An episode moving 5 mm a step for 6 frames, then still for 4: the still frames go, the
    /// last moving frame stays (its chunk still moves). In a labelled episode (DAgger) a still
    /// frame before a moving label stays as history but no window ends at it.
    #[test]
    fn idle_frames_are_not_trained_on_and_moving_frames_kept() {
        let mut store = FrameStore::synthetic(4, 2, 10, 1);
        for e in &mut store.episodes {
            for t in 0..10 {
                let x = t.min(6) as f32 * 0.005;
                e.state[t] = [x, 0.0, 0.05];
                e.action[t] = [(t + 1).min(6) as f32 * 0.005, 0.0, 0.05];
            }
        }
        // The second episode's labels are its actions, but frame 8's moves (the policy pushed
        // the probe off where the expert had finished, and the expert brings it back).
        let labelled = &mut store.episodes[1];
        labelled.chunk = 2;
        labelled.labels = (0..10).flat_map(|t| [labelled.action[t], labelled.action[t]]).collect();
        labelled.labels[8 * 2] = [0.0, 0.01, 0.05];
        let dropped = store.drop_idle_frames(3);
        assert_eq!(store.episodes[0].len(), 6, "frames 0-5 move the tip; 6-9 keep it at x = 30 mm");
        assert_eq!(store.episodes[0].steps, (0..6).collect::<Vec<_>>());
        assert_eq!(store.episodes[0].rgb.len(), 6 * 4 * 4 * 3);
        assert_eq!(store.episodes[0].depth.len(), 6 * 4 * 4);
        assert_eq!(store.episodes[1].len(), 9, "frame 8's label moves the tip: frames 0-8 stay as history");
        assert_eq!(store.episodes[1].labels.len(), 9 * 2);
        assert_eq!(store.episodes[1].steps, vec![0, 1, 2, 3, 4, 5, 8], "still labels at 6 and 7 are not trained on");
        assert_eq!(dropped, 4 + 3);
        assert_eq!(store.trained_frames(), 6 + 7);
        assert_eq!(store.frames(), 6 + 9);
    }
}
