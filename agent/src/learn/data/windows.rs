//! Training windows and batches: [`WindowSampler`] draws windows (T frames of history ending at
//! step t, padded with the episode's first frame; the K actions from t, padded past the end and
//! masked) from a [`FrameStore`] and turns them into tensors ([`Batch`]).

use super::frames::FrameStore;
use super::normalise::Normalisation;
use super::pixels::{draw_shift, push_depth, push_rgb, shifted};
use crate::learn::model::MactConfig;
use burn::prelude::*;
use std::collections::HashMap;
use tissue_scan_core::augment::augment;
use tissue_scan_core::rng::Rng;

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
    /// Normalised past tip positions, newest first (`[B, P, 3]`, with past-position tokens).
    pub past_positions: Option<Tensor<3>>,
    /// True where the chunk runs past the episode's end, `[B, K]`.
    pub pad: Tensor<2, Bool>,
    /// 1 where the chunk is real, 0 where padded, `[B, K, 1]`.
    pub mask: Tensor<3>,
    /// Windows.
    pub windows: usize,
    /// Distinct frames run through the backbone.
    pub frames: usize,
    /// The first rows of `rgb` that the backbone is trained through (all of them unless the
    /// sampler leaves memory frames untracked).
    pub tracked_frames: usize,
    /// Real (unpadded) chunk steps over all windows.
    pub real_actions: usize,
}

/// A window: episode and the step it ends at.
pub type Window = (usize, usize);

/// Builds batches of windows from a [`FrameStore`].
#[derive(Clone)]
pub struct WindowSampler<'a> {
    /// The frames.
    pub store: &'a FrameStore,
    /// Normalisation.
    pub norm: &'a Normalisation,
    /// The network the batches are for: its memory (T, frame stride, past positions), K and
    /// whether it reads depth.
    pub model: &'a MactConfig,
    /// Train the backbone through the memory frames too; false: only the frames that are some
    /// window's current frame are tracked, listed first in the batch ([`Batch::tracked_frames`]).
    pub memory_grad: bool,
    /// Run frames shared by overlapping windows through the backbone once.
    pub share_frames: bool,
    /// Augmentation strength (0 = none).
    pub augment: f32,
    /// One augmentation per window (the same transform on its T frames) or one per frame.
    pub augment_scope: AugmentScope,
    /// Random translation by up to this many pixels per axis, drawn with the augmentation (0: none).
    pub shift: usize,
}

/// What one augmentation draw covers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
pub enum AugmentScope {
    /// All T frames of a window get the same transform, so the motion between them, which the
    /// memory reads, stays what the camera saw.
    Window,
    /// Each distinct frame gets its own draw (frames shared by overlapping windows are
    /// augmented once).
    Frame,
}

impl WindowSampler<'_> {
    /// `batch` windows from `episodes`: groups of `group` consecutive windows of one episode,
    /// each group at an independent random place (group 1: independent random windows); they
    /// end at the episodes' trained steps only.
    pub fn sample(&self, episodes: &[usize], batch: usize, group: usize, rng: &mut Rng) -> Vec<Window> {
        let steps = |e: usize| &self.store.episodes[e].steps;
        let total: usize = episodes.iter().map(|&e| steps(e).len()).sum();
        let group = group.max(1);
        let mut out = Vec::with_capacity(batch);
        while out.len() < batch {
            let mut at = rng.below(total);
            let e = *episodes
                .iter()
                .find(|&&e| {
                    let n = steps(e).len();
                    if at < n {
                        true
                    } else {
                        at -= n;
                        false
                    }
                })
                .expect("index within the total");
            let n = steps(e).len();
            let start = at.min(n.saturating_sub(group));
            for &t in &steps(e)[start..(start + group).min(n)] {
                if out.len() < batch {
                    out.push((e, t));
                }
            }
        }
        out
    }

    /// Every `stride`-th window of `episodes` (validation), at their trained steps.
    pub fn all(&self, episodes: &[usize], stride: usize) -> Vec<Window> {
        episodes
            .iter()
            .flat_map(|&e| self.store.episodes[e].steps.iter().step_by(stride.max(1)).map(move |&t| (e, t)))
            .collect()
    }

    /// The chunk targets of `windows` inside their episodes (the rest are padding): what the
    /// L1 averages over.
    pub fn real_actions(&self, windows: &[Window]) -> usize {
        windows
            .iter()
            .map(|&(e, t)| (0..self.model.chunk).filter(|&i| self.store.episodes[e].target(t, i).1).count())
            .sum()
    }

    /// The tensors of `windows`; augmentations drawn from `rng` (None: no augmentation).
    pub fn batch(&self, windows: &[Window], rng: Option<&mut Rng>, device: &Device) -> Batch {
        let s = self.store.size;
        let augmenting = rng.is_some() && (self.augment > 0.0 || self.shift > 0);
        let per_window = augmenting && self.augment_scope == AugmentScope::Window;
        // With `share_frames`, a frame's row is shared by every window that shows it with the
        // same pixels: within a window (the padding repeats the first frame), and across windows
        // unless each window has its own augmentation.
        // Each window's frames, oldest first; before the episode's start, its first frame.
        let (history, stride) = (self.model.history, self.model.frame_stride.max(1));
        let frame_of = |w: usize, (e, t): Window, j: usize| {
            let owner = if per_window { w } else { 0 };
            (owner, e, t.saturating_sub((history - 1 - j) * stride))
        };
        let mut slot: HashMap<(usize, usize, usize), i64> = HashMap::new();
        let mut order: Vec<(usize, usize, usize)> = Vec::new();
        let mut row_of = |frame: (usize, usize, usize), order: &mut Vec<(usize, usize, usize)>| {
            if !self.share_frames {
                order.push(frame);
                return order.len() as i64 - 1;
            }
            *slot.entry(frame).or_insert_with(|| {
                order.push(frame);
                order.len() as i64 - 1
            })
        };
        let mut index = vec![0i64; windows.len() * history];
        // Untracked memory: the current frames take the first rows.
        let current = history - 1;
        let mut tracked_frames = 0;
        if !self.memory_grad {
            for (w, &window) in windows.iter().enumerate() {
                index[w * history + current] = row_of(frame_of(w, window, current), &mut order);
            }
            tracked_frames = order.len();
        }
        for (w, &window) in windows.iter().enumerate() {
            for j in 0..history {
                if self.memory_grad || j != current {
                    index[w * history + j] = row_of(frame_of(w, window, j), &mut order);
                }
            }
        }
        if self.memory_grad {
            tracked_frames = order.len();
        }
        // Per window: one seed per window, replayed for each of its frames (same draws, same
        // transform). Per frame: one stream of draws over the distinct frames.
        let mut rng = rng;
        let window_seeds: Vec<u64> = match rng.as_deref_mut() {
            Some(rng) if per_window => windows.iter().map(|_| rng.next_u64()).collect(),
            _ => Vec::new(),
        };
        let (mut rgb, mut depth) = (Vec::with_capacity(order.len() * 3 * s * s), Vec::new());
        let mut scratch = vec![0u8; s * s * 3];
        let (mut shifted_rgb, mut shifted_depth) = (vec![0u8; s * s * 3], vec![0u16; s * s]);
        for &(owner, e, t) in &order {
            let ep = &self.store.episodes[e];
            scratch.copy_from_slice(&ep.rgb[t * s * s * 3..(t + 1) * s * s * 3]);
            // The augmentation's draws, then the shift's, from one generator: per window, the
            // same for all its frames; the depth frame moves with its RGB frame.
            let mut transform = |rng: &mut Rng| {
                augment(&mut scratch, s, self.augment, rng);
                draw_shift(self.shift, rng)
            };
            let moved = if per_window {
                transform(&mut Rng::new(window_seeds[owner]))
            } else if let Some(rng) = rng.as_deref_mut().filter(|_| augmenting) {
                transform(rng)
            } else {
                (0, 0)
            };
            push_rgb(&mut rgb, shifted(&scratch, &mut shifted_rgb, s, 3, moved), s);
            if self.model.depth {
                let frame = &ep.depth[t * s * s..(t + 1) * s * s];
                push_depth(&mut depth, shifted(frame, &mut shifted_depth, s, 1, moved), s);
            }
        }
        let (b, k) = (windows.len(), self.model.chunk);
        let (mut state, mut actions, mut pad) =
            (Vec::with_capacity(b * 3), Vec::with_capacity(b * k * 3), Vec::with_capacity(b * k));
        let (positions, position_stride) = (self.model.position_history, self.model.position_stride.max(1));
        let mut past = Vec::with_capacity(b * positions * 3);
        for &(e, t) in windows {
            let ep = &self.store.episodes[e];
            let tip = ep.state[t];
            state.extend(self.norm.state(tip));
            // Newest first; before the episode's start, its first position.
            for p in 1..=positions {
                past.extend(self.norm.state(ep.state[t.saturating_sub(p * position_stride)]));
            }
            for i in 0..k {
                let (target, real) = ep.target(t, i);
                actions.extend(self.norm.offset(target, tip));
                pad.push(!real);
            }
        }
        let n = order.len();
        let mask: Vec<f32> = pad.iter().map(|&p| if p { 0.0 } else { 1.0 }).collect();
        let real_actions = pad.iter().filter(|&&p| !p).count();
        Batch {
            rgb: Tensor::from_data(TensorData::new(rgb, [n, 3, s, s]), device),
            depth: self.model.depth.then(|| Tensor::from_data(TensorData::new(depth, [n, 3, s, s]), device)),
            index: Tensor::from_data(TensorData::new(index, [b * history]), device),
            state: Tensor::from_data(TensorData::new(state, [b, 3]), device),
            past_positions: (positions > 0)
                .then(|| Tensor::from_data(TensorData::new(past, [b, positions, 3]), device)),
            actions: Tensor::from_data(TensorData::new(actions, [b, k, 3]), device),
            pad: Tensor::from_data(TensorData::new(pad, [b, k]), device),
            mask: Tensor::from_data(TensorData::new(mask, [b, k, 1]), device),
            windows: b,
            frames: n,
            tracked_frames,
            real_actions,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const UNIT: Normalisation =
        Normalisation { state_mean: [0.0; 3], state_std: [1.0; 3], offset_mean: [0.0; 3], offset_std: [1.0; 3] };

    /// A sampler of shared, unaugmented frames, tracked memory.
    fn plain_sampler<'a>(store: &'a FrameStore, norm: &'a Normalisation, model: &'a MactConfig) -> WindowSampler<'a> {
        WindowSampler {
            store,
            norm,
            model,
            memory_grad: true,
            share_frames: true,
            augment: 0.0,
            augment_scope: AugmentScope::Window,
            shift: 0,
        }
    }

    /// Windows end at trained steps only, and a window ending after an untrained frame still
    /// shows it in its history.
    #[test]
    fn windows_end_at_trained_steps_and_keep_the_others_as_history() {
        let mut store = FrameStore::synthetic(4, 2, 10, 3);
        store.episodes[1].steps = vec![0, 1, 2, 5, 8, 9];
        let norm = UNIT;
        let model = MactConfig::new().with_history(4).with_chunk(2);
        let sampler = plain_sampler(&store, &norm, &model);
        let trained = |&(e, t): &Window| store.episodes[e].steps.contains(&t);
        let mut rng = Rng::new(7);
        for group in [1, 2, 4] {
            let drawn: Vec<Window> = (0..200).flat_map(|_| sampler.sample(&[0, 1], 8, group, &mut rng)).collect();
            assert!(drawn.iter().all(trained), "group {group}: a window ended at an untrained frame");
            let ends: std::collections::HashSet<Window> = drawn.into_iter().collect();
            assert_eq!(ends.len(), 10 + 6, "group {group}: every trained step is drawn");
        }
        let all = sampler.all(&[1], 2);
        assert_eq!(all, vec![(1, 0), (1, 2), (1, 8)], "every second trained step of episode 1");
        let batch = sampler.batch(&[(1, 8)], None, &Device::default());
        assert_eq!(batch.frames, 4, "frames 5-8 are its history, 6 and 7 included");
    }

    /// Past tip positions go newest first, `position_stride` steps apart, padded with the
    /// episode's first position.
    #[test]
    fn past_positions_step_back_by_their_stride_and_pad_with_the_first() {
        let store = FrameStore::synthetic(4, 1, 10, 3);
        let norm = UNIT;
        let model = MactConfig::new().with_history(1).with_position_history(3).with_position_stride(2);
        let sampler = plain_sampler(&store, &norm, &model);
        let batch = sampler.batch(&[(0, 5), (0, 1)], None, &Device::default());
        let past = batch.past_positions.expect("past positions").into_data().try_to_vec::<f32>().unwrap();
        let tip = |t: usize| store.episodes[0].state[t];
        let expected: Vec<f32> = [3, 1, 0, 0, 0, 0].iter().flat_map(|&t| tip(t)).collect();
        assert_eq!(past, expected, "steps 3 1 0 before step 5, the first position thrice before step 1");
        assert_ne!(tip(3), tip(1), "the synthetic tip moves");
        let none = MactConfig::new();
        assert!(
            WindowSampler { model: &none, ..sampler }
                .batch(&[(0, 5)], None, &Device::default())
                .past_positions
                .is_none()
        );
    }

    /// A shift moves every frame of a window alike (per-window scope), windows differently, and
    /// nothing without a generator.
    #[test]
    fn a_window_is_shifted_as_one_and_only_when_augmenting() {
        // Constant frames show no shift; a gradient image does.
        let mut store = FrameStore::synthetic(8, 2, 10, 3);
        for ep in &mut store.episodes {
            for (i, v) in ep.rgb.iter_mut().enumerate() {
                *v = ((i / 3) % 64 * 4) as u8;
            }
        }
        let norm = UNIT;
        let model = MactConfig::new().with_history(3).with_chunk(2);
        let sampler = WindowSampler { shift: 2, share_frames: false, ..plain_sampler(&store, &norm, &model) };
        let pixels = |b: &Batch| b.rgb.clone().into_data().try_to_vec::<f32>().unwrap();
        let windows = [(0, 5), (1, 5)];
        let plain = pixels(&sampler.batch(&windows, None, &Device::default()));
        let frame = 3 * 8 * 8;
        let frames = |v: &[f32]| v.chunks(frame).map(|c| c.to_vec()).collect::<Vec<_>>();
        let mut differs = false;
        for seed in 0..10 {
            let shifted = frames(&pixels(&sampler.batch(&windows, Some(&mut Rng::new(seed)), &Device::default())));
            let (a, b) = (&shifted[..3], &shifted[3..]);
            assert!(a.iter().all(|f| f == &a[0]) && b.iter().all(|f| f == &b[0]), "seed {seed}: one window, one shift");
            differs |= a[0] != b[0];
        }
        assert!(differs, "two windows drew the same shift ten times");
        assert!(frames(&plain).iter().all(|f| f == &frames(&plain)[0]), "no generator, no shift");
    }
}
