//! Demonstrations -> training batches. Every frame of the datasets is decoded once, resized to
//! the model's image size and held in memory as bytes ([`FrameStore`]; a cache file beside each
//! dataset keeps the decoded frames across runs and is rebuilt when the dataset changes).
//! [`WindowSampler`] draws windows (T frames of history ending at step t, padded with the
//! episode's first frame; the K actions from t, padded past the end and masked) and turns them
//! into tensors.

use crate::dataset::{Dataset, DatasetError};
use burn::prelude::*;
use std::collections::HashMap;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use tissue_scan_core::augment::augment;
use tissue_scan_core::image_io::decode_png;
use tissue_scan_core::rng::Rng;

/// Errors while preparing data; each names the file.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// The dataset itself.
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    /// A cache or stats file.
    #[error("{path}: {reason}")]
    File {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        reason: String,
    },
}

fn file_error(path: &Path, reason: impl std::fmt::Display) -> DataError {
    DataError::File { path: path.to_path_buf(), reason: reason.to_string() }
}

/// Square-image box filter: each output pixel averages the input pixels whose centres fall in
/// its footprint. `channels` interleaved values per pixel; `valid` skips zeros (depth: 0 is
/// "no reading", not a distance).
fn resize<T: Copy + Into<f32>>(src: &[T], from: usize, to: usize, channels: usize, skip_zero: bool) -> Vec<f32> {
    let mut out = vec![0.0f32; to * to * channels];
    let scale = from as f32 / to as f32;
    let span = |o: usize| {
        let lo = ((o as f32 * scale).ceil() as usize).min(from - 1);
        let hi = (((o + 1) as f32 * scale).ceil() as usize).clamp(lo + 1, from);
        lo..hi
    };
    for oy in 0..to {
        for ox in 0..to {
            for c in 0..channels {
                let (mut sum, mut n) = (0.0f32, 0u32);
                for y in span(oy) {
                    for x in span(ox) {
                        let v: f32 = src[(y * from + x) * channels + c].into();
                        if !(skip_zero && v == 0.0) {
                            sum += v;
                            n += 1;
                        }
                    }
                }
                out[(oy * to + ox) * channels + c] = if n > 0 { sum / n as f32 } else { 0.0 };
            }
        }
    }
    out
}

/// RGB bytes of side `from` -> side `to`.
pub fn resize_rgb(rgb: &[u8], from: usize, to: usize) -> Vec<u8> {
    if from == to {
        return rgb.to_vec();
    }
    resize(rgb, from, to, 3, false).into_iter().map(|v| v.round() as u8).collect()
}

/// Depth in millimetres (0 = invalid) of side `from` -> side `to`, averaging valid readings.
pub fn resize_depth_mm(depth: &[u16], from: usize, to: usize) -> Vec<u16> {
    if from == to {
        return depth.to_vec();
    }
    let wide: Vec<f32> = depth.iter().map(|&d| d as f32).collect();
    resize(&wide, from, to, 1, true).into_iter().map(|v| v.round() as u16).collect()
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

const CACHE_MAGIC: &[u8] = b"MACT-FRAMES-1\n";

/// A fingerprint of a dataset's content: its metadata files (the episode table changes with
/// every added episode) and the requested size.
fn fingerprint(root: &Path, size: usize) -> Result<String, DataError> {
    let mut parts = vec![format!("size={size}")];
    for rel in ["meta/info.json", "meta/episodes/chunk-000/file-000.parquet"] {
        let path = root.join(rel);
        let bytes = std::fs::read(&path).map_err(|e| file_error(&path, e))?;
        let hash = crate::fnv1a(&bytes);
        parts.push(format!("{rel}={}:{hash:016x}", bytes.len()));
    }
    Ok(parts.join(";"))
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
    }
    Ok(out)
}

fn write_cache(path: &Path, key: &str, episodes: &[EpisodeFrames]) -> std::io::Result<()> {
    let tmp = path.with_extension("tmp");
    let mut w = std::io::BufWriter::new(std::fs::File::create(&tmp)?);
    w.write_all(CACHE_MAGIC)?;
    let lengths: Vec<usize> = episodes.iter().map(|e| e.len()).collect();
    let header = serde_json::json!({"key": key, "lengths": lengths}).to_string();
    w.write_all(header.as_bytes())?;
    w.write_all(b"\n")?;
    for e in episodes {
        w.write_all(&e.rgb)?;
        for d in &e.depth {
            w.write_all(&d.to_le_bytes())?;
        }
        for v in e.state.iter().chain(&e.action).flatten() {
            w.write_all(&v.to_le_bytes())?;
        }
    }
    w.into_inner().map_err(|e| e.into_error())?.sync_all()?;
    std::fs::rename(tmp, path)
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
    for n in lengths {
        let rgb = take(n * size * size * 3)?.to_vec();
        let depth = take(n * size * size * 2)?.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect();
        let state = floats(take(n * 12)?);
        let action = floats(take(n * 12)?);
        episodes.push(EpisodeFrames { rgb, depth, state, action });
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
            })
            .collect();
        FrameStore { size, source_size: size, episodes }
    }

    /// Frames in all episodes.
    pub fn frames(&self) -> usize {
        self.episodes.iter().map(|e| e.len()).sum()
    }
}

/// How positions are normalised: the tip by the datasets' `stats.json`, predicted actions as
/// offsets from the current tip by statistics of the training windows.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Normalisation {
    /// Tip position mean (m), from stats.json.
    pub state_mean: [f32; 3],
    /// Tip position std (m), from stats.json.
    pub state_std: [f32; 3],
    /// Mean of `action[t + k] - state[t]` (m) over training windows, k < K.
    pub offset_mean: [f32; 3],
    /// Std of the same.
    pub offset_std: [f32; 3],
}

impl Normalisation {
    /// State statistics pooled from each dataset's `meta/stats.json` (weighted by frame count),
    /// offset statistics from `train` episodes of `store`.
    pub fn compute(roots: &[PathBuf], store: &FrameStore, train: &[usize], chunk: usize) -> Result<Self, DataError> {
        let (mut n, mut sum, mut sq) = (0.0f64, [0.0f64; 3], [0.0f64; 3]);
        for root in roots {
            let path = root.join("meta/stats.json");
            let text = std::fs::read_to_string(&path).map_err(|e| file_error(&path, e))?;
            let stats: serde_json::Value = serde_json::from_str(&text).map_err(|e| file_error(&path, e))?;
            let s = &stats["observation.state"];
            let vec3 = |k: &str| -> Result<[f64; 3], DataError> {
                serde_json::from_value::<[f64; 3]>(s[k].clone())
                    .map_err(|_| file_error(&path, format!("no `observation.state.{k}` of 3 numbers")))
            };
            let (mean, std) = (vec3("mean")?, vec3("std")?);
            let count = s["count"].as_f64().ok_or_else(|| file_error(&path, "no `observation.state.count`"))?;
            n += count;
            for i in 0..3 {
                sum[i] += mean[i] * count;
                sq[i] += (std[i].powi(2) + mean[i].powi(2)) * count;
            }
        }
        let state_mean = sum.map(|s| s / n);
        let state_std: [f64; 3] = std::array::from_fn(|i| (sq[i] / n - state_mean[i].powi(2)).max(1e-12).sqrt());
        let (mut m, mut s2, mut count) = ([0.0f64; 3], [0.0f64; 3], 0.0f64);
        for &e in train {
            let ep = &store.episodes[e];
            for t in 0..ep.len() {
                for k in 0..chunk.min(ep.len() - t) {
                    for i in 0..3 {
                        let d = (ep.action[t + k][i] - ep.state[t][i]) as f64;
                        m[i] += d;
                        s2[i] += d * d;
                    }
                    count += 1.0;
                }
            }
        }
        let offset_mean = m.map(|v| v / count.max(1.0));
        let offset_std: [f64; 3] =
            std::array::from_fn(|i| (s2[i] / count.max(1.0) - offset_mean[i].powi(2)).max(1e-12).sqrt());
        let f = |a: [f64; 3]| a.map(|v| v as f32);
        Ok(Normalisation {
            state_mean: f(state_mean),
            state_std: f(state_std),
            offset_mean: f(offset_mean),
            offset_std: f(offset_std),
        })
    }

    /// Normalised tip position.
    pub fn state(&self, p: [f32; 3]) -> [f32; 3] {
        std::array::from_fn(|i| (p[i] - self.state_mean[i]) / self.state_std[i])
    }

    /// Normalised target offset of `target` from the tip `from`.
    pub fn offset(&self, target: [f32; 3], from: [f32; 3]) -> [f32; 3] {
        std::array::from_fn(|i| (target[i] - from[i] - self.offset_mean[i]) / self.offset_std[i])
    }

    /// The absolute target that normalised offset `o` from tip `from` means.
    pub fn target(&self, o: [f32; 3], from: [f32; 3]) -> [f32; 3] {
        std::array::from_fn(|i| from[i] + o[i] * self.offset_std[i] + self.offset_mean[i])
    }
}

/// ImageNet mean and std (the backbone's usual input scaling), per RGB channel.
const RGB_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const RGB_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Appends one RGB frame (HWC bytes) as normalised CHW floats.
pub fn push_rgb(out: &mut Vec<f32>, rgb: &[u8], size: usize) {
    for c in 0..3 {
        out.extend((0..size * size).map(|p| (rgb[p * 3 + c] as f32 / 255.0 - RGB_MEAN[c]) / RGB_STD[c]));
    }
}

/// Appends one depth frame (mm) as 3 identical normalised channels: 0-300 mm -> about -2..2.
pub fn push_depth(out: &mut Vec<f32>, depth_mm: &[u16], size: usize) {
    let start = out.len();
    out.extend(depth_mm[..size * size].iter().map(|&d| (d as f32 / 300.0 - 0.5) / 0.25));
    out.extend_from_within(start..start + size * size);
    out.extend_from_within(start..start + size * size);
}

/// One training batch as tensors.
pub struct Batch {
    /// Distinct frames, `[N, 3, S, S]`.
    pub rgb: Tensor<4>,
    /// Distinct depth frames, `[N, 3, S, S]`.
    pub depth: Option<Tensor<4>>,
    /// For each window, its T frames (oldest first) as rows of `rgb`, `[B * T]`.
    pub index: Tensor<1, Int>,
    /// Normalised tip, `[B, 3]`.
    pub state: Tensor<2>,
    /// Normalised target offsets, `[B, K, 3]`.
    pub actions: Tensor<3>,
    /// True where the chunk runs past the episode's end, `[B, K]`.
    pub pad: Tensor<2, Bool>,
    /// 1 where the chunk is real, 0 where padded, `[B, K, 1]`.
    pub mask: Tensor<3>,
    /// Windows.
    pub windows: usize,
    /// Distinct frames run through the backbone.
    pub frames: usize,
}

/// A window: episode and the step it ends at.
pub type Window = (usize, usize);

/// Builds batches of windows from a [`FrameStore`].
pub struct WindowSampler<'a> {
    /// The frames.
    pub store: &'a FrameStore,
    /// Normalisation.
    pub norm: &'a Normalisation,
    /// T.
    pub history: usize,
    /// K.
    pub chunk: usize,
    /// Build depth tensors.
    pub depth: bool,
    /// Run frames shared by overlapping windows through the backbone once.
    pub share_frames: bool,
    /// Augmentation strength (0 = none).
    pub augment: f32,
}

impl WindowSampler<'_> {
    /// `batch` windows from `episodes`: groups of `group` consecutive windows of one episode,
    /// each group at an independent random place (group 1: independent random windows).
    pub fn sample(&self, episodes: &[usize], batch: usize, group: usize, rng: &mut Rng) -> Vec<Window> {
        let total: usize = episodes.iter().map(|&e| self.store.episodes[e].len()).sum();
        let group = group.max(1);
        let mut out = Vec::with_capacity(batch);
        while out.len() < batch {
            let mut at = rng.below(total);
            let e = *episodes
                .iter()
                .find(|&&e| {
                    let n = self.store.episodes[e].len();
                    if at < n {
                        true
                    } else {
                        at -= n;
                        false
                    }
                })
                .expect("index within the total");
            let n = self.store.episodes[e].len();
            let start = at.min(n.saturating_sub(group));
            for t in start..(start + group).min(n) {
                if out.len() < batch {
                    out.push((e, t));
                }
            }
        }
        out
    }

    /// Every window of `episodes` whose step is a multiple of `stride` (validation).
    pub fn all(&self, episodes: &[usize], stride: usize) -> Vec<Window> {
        episodes
            .iter()
            .flat_map(|&e| (0..self.store.episodes[e].len()).step_by(stride.max(1)).map(move |t| (e, t)))
            .collect()
    }

    /// The tensors of `windows`; augmentations drawn from `rng` (None: no augmentation).
    pub fn batch(&self, windows: &[Window], rng: Option<&mut Rng>, device: &Device) -> Batch {
        let s = self.store.size;
        let mut slot: HashMap<(usize, usize), i64> = HashMap::new();
        let mut order: Vec<(usize, usize)> = Vec::new();
        let mut index = Vec::with_capacity(windows.len() * self.history);
        for &(e, t) in windows {
            for j in 0..self.history {
                // History oldest first; before the episode's start, its first frame.
                let frame = (e, (t + j + 1).saturating_sub(self.history));
                let row = if self.share_frames {
                    *slot.entry(frame).or_insert_with(|| {
                        order.push(frame);
                        order.len() as i64 - 1
                    })
                } else {
                    order.push(frame);
                    order.len() as i64 - 1
                };
                index.push(row);
            }
        }
        let mut rng = rng;
        let (mut rgb, mut depth) = (Vec::with_capacity(order.len() * 3 * s * s), Vec::new());
        let mut scratch = vec![0u8; s * s * 3];
        for &(e, t) in &order {
            let ep = &self.store.episodes[e];
            scratch.copy_from_slice(&ep.rgb[t * s * s * 3..(t + 1) * s * s * 3]);
            if let Some(rng) = rng.as_deref_mut().filter(|_| self.augment > 0.0) {
                augment(&mut scratch, s, self.augment, rng);
            }
            push_rgb(&mut rgb, &scratch, s);
            if self.depth {
                push_depth(&mut depth, &ep.depth[t * s * s..(t + 1) * s * s], s);
            }
        }
        let (b, k) = (windows.len(), self.chunk);
        let (mut state, mut actions, mut pad) =
            (Vec::with_capacity(b * 3), Vec::with_capacity(b * k * 3), Vec::with_capacity(b * k));
        for &(e, t) in windows {
            let ep = &self.store.episodes[e];
            let tip = ep.state[t];
            state.extend(self.norm.state(tip));
            for i in 0..k {
                let past_end = t + i >= ep.len();
                let target = ep.action[(t + i).min(ep.len() - 1)];
                actions.extend(self.norm.offset(target, tip));
                pad.push(past_end);
            }
        }
        let n = order.len();
        let mask: Vec<f32> = pad.iter().map(|&p| if p { 0.0 } else { 1.0 }).collect();
        Batch {
            rgb: Tensor::from_data(TensorData::new(rgb, [n, 3, s, s]), device),
            depth: self.depth.then(|| Tensor::from_data(TensorData::new(depth, [n, 3, s, s]), device)),
            index: Tensor::from_data(TensorData::new(index, [b * self.history]), device),
            state: Tensor::from_data(TensorData::new(state, [b, 3]), device),
            actions: Tensor::from_data(TensorData::new(actions, [b, k, 3]), device),
            pad: Tensor::from_data(TensorData::new(pad, [b, k]), device),
            mask: Tensor::from_data(TensorData::new(mask, [b, k, 1]), device),
            windows: b,
            frames: n,
        }
    }
}
