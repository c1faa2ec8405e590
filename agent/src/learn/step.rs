//! One optimizer step, data-parallel: the batch is split over `workers` forked copies of the
//! model, each on its own one-thread rayon pool (so two workers never stack on two threads),
//! whose gradients add up to the whole batch's (see [`super::loss::loss_of_part`]) in one AdamW
//! step over the whole model ([`TrainingOptimizer`], which sums them as it updates). Every random
//! draw follows from the step's seed whatever the threads do: windows, augmentations and the
//! CVAE's noise are drawn in order into a [`StepInput`] before the step (during the previous
//! step's tail), and each worker seeds its dropout masks ([`super::model::dropout`]). BatchNorm normalises each worker's part
//! by its own statistics; the running statistics are shared by the copies and averaged (burn's
//! `RunningState`).

use super::data::windows::{Batch, Window, WindowSampler};
use super::kernels::TrainingOptimizer;
use super::loss::{Whole, loss_of_part, scalar};
use super::model::Mact;
use super::model::dropout;
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::prelude::*;
use tissue_scan_core::rng::Rng;

/// The data-parallel workers: one single-thread rayon pool each (none for a single worker, which
/// runs on the calling thread with the global pool, as training did before workers).
pub struct Workers {
    count: usize,
    pools: Vec<rayon::ThreadPool>,
}

impl Workers {
    /// `n` workers (at least one).
    pub fn new(n: usize) -> Workers {
        let count = n.max(1);
        let pools = (0..if count > 1 { count } else { 0 })
            .map(|i| {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(1)
                    .thread_name(move |_| format!("mact-worker-{i}"))
                    .build()
                    .expect("a one-thread pool")
            })
            .collect();
        Workers { count, pools }
    }

    /// Workers.
    pub fn len(&self) -> usize {
        self.count
    }

    /// Never: there is at least one.
    pub fn is_empty(&self) -> bool {
        self.count == 0
    }
}

/// What one step did: the batch's L1 and KL (as the whole batch's loss terms) and the distinct
/// frames it ran through the backbones.
#[derive(Clone, Copy, Debug)]
pub struct StepStats {
    /// Masked L1 of the batch.
    pub l1: f64,
    /// KL of the batch.
    pub kl: f64,
    /// Distinct frames through the backbone.
    pub frames: usize,
}

/// The parts of `windows` for `n` workers: contiguous, sizes differing by at most one, none
/// empty.
fn parts(windows: &[Window], n: usize) -> Vec<&[Window]> {
    let n = n.clamp(1, windows.len().max(1));
    let (base, extra) = (windows.len() / n, windows.len() % n);
    let mut out = Vec::with_capacity(n);
    let mut at = 0;
    for i in 0..n {
        let len = base + usize::from(i < extra);
        out.push(&windows[at..at + len]);
        at += len;
    }
    out
}

/// What one step consumes, built before it (on another thread while the previous step runs, see
/// [`train_step_prefetching`]): each worker's part of the batch with its CVAE noise, drawn in
/// order from one generator, so the split and the thread change no draw.
pub struct StepInput {
    parts: Vec<(Batch, Tensor<2>)>,
    whole: Whole,
}

impl StepInput {
    /// The input for `windows`, split for `workers` workers; `rng` draws the augmentations and the
    /// noise.
    pub fn new(
        sampler: &WindowSampler,
        windows: &[Window],
        rng: &mut Rng,
        workers: usize,
        latent_dim: usize,
        device: &Device,
    ) -> StepInput {
        let whole = Whole { windows: windows.len(), real_actions: sampler.real_actions(windows) };
        let parts = parts(windows, workers);
        // The augmentations window by window, then the noise for the whole batch, sliced.
        let batches: Vec<Batch> = parts.iter().map(|part| sampler.batch(part, Some(rng), device)).collect();
        let noise: Vec<f32> = (0..windows.len() * latent_dim).map(|_| standard_normal(rng)).collect();
        let mut rows = noise.chunks(latent_dim.max(1));
        let parts = batches
            .into_iter()
            .zip(&parts)
            .map(|(batch, part)| {
                let noise: Vec<f32> = rows.by_ref().take(part.len()).flatten().copied().collect();
                (batch, Tensor::from_data(TensorData::new(noise, [part.len(), latent_dim]), device))
            })
            .collect();
        StepInput { parts, whole }
    }

    /// The input of a step seeded `seed`: `batch_size` windows drawn from `episodes` (in groups
    /// of `window_group`), then their augmentations and noise, all from that seed.
    #[allow(clippy::too_many_arguments)]
    pub fn sampled(
        sampler: &WindowSampler,
        episodes: &[usize],
        batch_size: usize,
        window_group: usize,
        seed: u64,
        workers: usize,
        latent_dim: usize,
        device: &Device,
    ) -> StepInput {
        let mut rng = Rng::new(seed);
        let windows = sampler.sample(episodes, batch_size, window_group, &mut rng);
        StepInput::new(sampler, &windows, &mut rng, workers, latent_dim, device)
    }

    /// Windows in the batch.
    pub fn windows(&self) -> usize {
        self.whole.windows
    }
}

/// A standard normal draw (Box-Muller), from our generator rather than the backend's one
/// process-wide generator, which a step built on another thread would share.
fn standard_normal(rng: &mut Rng) -> f32 {
    let u = rng.uniform(f64::EPSILON, 1.0);
    let v = rng.uniform(0.0, 1.0);
    ((-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()) as f32
}

/// One optimizer step on `input` with learning rate `lr`. `seed` seeds the workers' dropout.
pub fn train_step(
    model: Mact,
    optim: &mut TrainingOptimizer,
    input: StepInput,
    lr: f64,
    kl_weight: f64,
    seed: u64,
    workers: &Workers,
) -> (Mact, StepStats) {
    let no_next: Option<fn() -> StepInput> = None;
    let (model, stats, _) = train_step_prefetching(model, optim, input, no_next, lr, kl_weight, seed, workers);
    (model, stats)
}

/// [`train_step`] while another thread builds the next step's input with `next` (when given).
/// It starts when the first worker finishes, on the core that worker frees: started beside two
/// workers, it would delay one of them, while the slower worker's last milliseconds leave a core
/// idle (T = 5: 141 against 131 samples/s, the medians of three interleaved rounds; T = 1 and 15
/// within noise). The optimizer then takes both cores if the build has finished, else the one
/// the build leaves.
#[allow(clippy::too_many_arguments)]
pub fn train_step_prefetching(
    model: Mact,
    optim: &mut TrainingOptimizer,
    input: StepInput,
    next: Option<impl FnOnce() -> StepInput + Send>,
    lr: f64,
    kl_weight: f64,
    seed: u64,
    workers: &Workers,
) -> (Mact, StepStats, Option<StepInput>) {
    let whole = input.whole;
    let work = |w: usize, part: &Mact, batch: &Batch, noise: Tensor<2>| {
        dropout::seed_thread(Rng::new(seed ^ (w as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15)).next_u64());
        let (total, l1, kl) = loss_of_part(part, batch, kl_weight, noise, whole);
        (GradientsParams::from_grads(total.backward(), part), scalar(l1), scalar(kl), batch.frames)
    };
    let next = std::sync::Mutex::new(next);
    std::thread::scope(|outer| {
        let building = std::sync::Mutex::new(None);
        let start_next = || {
            if let Some(build) = next.lock().expect("the next input's lock").take() {
                *building.lock().expect("the next input's lock") = Some(outer.spawn(build));
            }
        };
        let results: Vec<(GradientsParams, f64, f64, usize)> = if input.parts.len() == 1 {
            start_next();
            let (batch, noise) = input.parts.into_iter().next().expect("one part");
            vec![work(0, &model, &batch, noise)]
        } else {
            std::thread::scope(|s| {
                let handles: Vec<_> = input
                    .parts
                    .into_iter()
                    .enumerate()
                    .map(|(w, (batch, noise))| {
                        let (model, pool, start_next) = (&model, &workers.pools[w], &start_next);
                        s.spawn(move || {
                            // A fork (on the worker's thread): fresh autodiff nodes over the same
                            // parameters (same ids), so the workers' graphs never merge.
                            let part = model.clone().fork(&batch.rgb.device());
                            let result = pool.install(|| work(w, &part, &batch, noise));
                            start_next();
                            result
                        })
                    })
                    .collect();
                handles.into_iter().map(|h| h.join().expect("a training worker panicked")).collect()
            })
        };
        let frames = results.iter().map(|r| r.3).sum();
        let (mut l1, mut kl, mut grads) = (0.0, 0.0, Vec::with_capacity(results.len()));
        for (part, part_l1, part_kl, _) in results {
            grads.push(part);
            l1 += part_l1;
            kl += part_kl;
        }
        // Both cores for the update unless the next input is still being built on one.
        let spread = building.lock().expect("the next input's lock").as_ref().is_none_or(|h| h.is_finished());
        let model = optim.step(lr, model, grads, spread);
        let built = building.into_inner().expect("the next input's lock");
        (model, StepStats { l1, kl, frames }, built.map(|h| h.join().expect("building the next batch panicked")))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_batch_splits_into_near_equal_contiguous_parts() {
        let windows: Vec<Window> = (0..7).map(|t| (0, t)).collect();
        let sizes = |n| parts(&windows, n).iter().map(|p| p.len()).collect::<Vec<_>>();
        assert_eq!(sizes(1), [7]);
        assert_eq!(sizes(2), [4, 3]);
        assert_eq!(sizes(3), [3, 2, 2]);
        assert_eq!(sizes(9), [1; 7], "never an empty part");
        assert_eq!(parts(&windows, 2).concat(), windows);
    }
}
