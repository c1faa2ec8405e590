//! AdamW over the whole model at once: every parameter's update, the two workers' gradients'
//! sum included, in one pass over both cores.
//!
//! burn's `ModuleOptimizer` visits the module one parameter at a time on the calling thread, after
//! `GradientsAccumulator` has added the workers' gradients into fresh buffers, also on one thread:
//! at T = 1 that tail was ~10 ms of a ~57 ms step with one core idle (2.8 ms summing, 7.3 ms in the
//! optimizer; `docs/performance.md`). Here the parameters, their gradients and their moments are
//! gathered first, then cut into tasks of [`CHUNK`] values that rayon spreads over the cores; each
//! task adds the gradients and updates the moments and the parameter, writing the new values into
//! the first gradient's buffer, which becomes the parameter.
//!
//! The arithmetic is burn's AdamW's, in f32, and the checkpoint is burn's own optimizer record
//! (burnpack, the tensors and scalars burn's AdamW names), so a run saved by either resumes under
//! the other. Other backends, AMSGrad, cautious decay, clipping and `MACT_GENERIC_OPS=1` use burn's
//! optimizer.

use burn::backend::Flex;
use burn::module::{ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::optim::{AdamWConfig, GradientsAccumulator, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use burn::tensor::TensorData;
use burn_flex::FlexTensor;
use burn_pack::{Reader, Scalar, Writer};
use rayon::prelude::*;
use std::collections::HashMap;
use std::path::Path;

use super::flex::{generic_ops, on_flex, owned_contiguous};

/// Values per task when the update is spread over the cores.
const CHUNK: usize = 1 << 15;

/// The constants of burn's AdamW configuration that the update uses.
#[derive(Clone, Copy, Debug, serde::Deserialize)]
pub struct Hyper {
    beta_1: f32,
    beta_2: f32,
    epsilon: f32,
    weight_decay: f32,
}

/// The constants of one parameter's update.
#[derive(Clone, Copy, Debug)]
struct Step {
    hyper: Hyper,
    lr: f32,
    /// 1-based step count (bias correction).
    time: i32,
}

/// One task: a stretch of one parameter `p`, its gradients (`grad` first, then `extra`), and
/// its moments `m`, `v`. The moments are updated in place and the new parameter is written over
/// `grad`.
struct Task<'a> {
    p: &'a [f32],
    grad: &'a mut [f32],
    extra: Vec<&'a [f32]>,
    m: &'a mut [f32],
    v: &'a mut [f32],
    step: Step,
}

impl Task<'_> {
    fn run(self) {
        let Task { p, grad, extra, m, v, step } = self;
        for other in extra {
            for (g, &o) in grad.iter_mut().zip(other) {
                *g += o;
            }
        }
        let Hyper { beta_1, beta_2, epsilon, weight_decay } = step.hyper;
        let (c1, c2) = (1.0 - beta_1.powi(step.time), 1.0 - beta_2.powi(step.time));
        let decay = 1.0 - step.lr * weight_decay;
        for (((g, m), v), &p) in grad.iter_mut().zip(m.iter_mut()).zip(v.iter_mut()).zip(p) {
            *m = *m * beta_1 + *g * (1.0 - beta_1);
            *v = *v * beta_2 + *g * *g * (1.0 - beta_2);
            let delta = (*m / c1) / ((*v / c2).sqrt() + epsilon);
            *g = p * decay - delta * step.lr;
        }
    }
}

/// A parameter's AdamW state, as burn's `AdaptiveMomentumState` keeps it.
#[derive(Clone, Debug, PartialEq)]
struct Moments {
    /// Steps taken.
    time: u64,
    moment_1: Vec<f32>,
    moment_2: Vec<f32>,
    shape: Vec<usize>,
    /// The parameter's path in the module (the record's metadata, as burn writes it).
    path: String,
}

/// One parameter gathered for a step.
struct Gathered {
    id: ParamId,
    param: FlexTensor,
    grads: Vec<FlexTensor>,
    moments: Moments,
}

/// Gathers every float parameter with a gradient, taking the gradients out of `grads`.
struct Gather<'a> {
    grads: &'a mut [GradientsParams],
    states: &'a mut HashMap<ParamId, Moments>,
    path: Vec<String>,
    gathered: Vec<Gathered>,
}

/// A tensor's flex primitive (the optimizer runs without autodiff).
fn flex_of<const D: usize>(tensor: Tensor<D>) -> FlexTensor {
    let tensor = if tensor.device().is_autodiff() { tensor.inner() } else { tensor };
    tensor.try_into_primitive::<Flex>().expect("a flex tensor (WholeAdamW runs on flex only)")
}

impl ModuleVisitor for Gather<'_> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let grads: Vec<FlexTensor> = self
            .grads
            .iter_mut()
            .filter_map(|g| g.remove::<D>(param.id))
            .map(|g| owned_contiguous(flex_of(g)))
            .collect();
        if grads.is_empty() {
            return;
        }
        let value = param.val();
        let shape = value.shape().to_vec();
        let len = shape.iter().product();
        let moments = self.states.remove(&param.id).unwrap_or_else(|| Moments {
            time: 0,
            moment_1: vec![0.0; len],
            moment_2: vec![0.0; len],
            shape,
            path: self.path.join("."),
        });
        assert_eq!(moments.moment_1.len(), len, "the optimizer state of `{}` does not fit its parameter", moments.path);
        let mut flex = flex_of(value);
        if flex.as_slice::<f32>().is_none() {
            flex = owned_contiguous(flex);
        }
        self.gathered.push(Gathered { id: param.id, param: flex, grads, moments });
    }
}

/// Puts the updated values in place of the parameters, as trainable as they were.
struct Replace {
    updated: HashMap<ParamId, FlexTensor>,
}

impl ModuleMapper for Replace {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (id, old, mapper) = param.consume();
        let Some(new) = self.updated.remove(&id) else { return Param::from_mapped_value(id, old, mapper) };
        let new = Tensor::<D>::from_primitive::<Flex>(new);
        // As burn's optimizer restores a parameter: autodiff with the same strategy and grad flag.
        let new = if old.device().is_autodiff() {
            let mut lifted = Tensor::from_inner(new);
            if let Some(strategy) = old.gradient_checkpointing_strategy() {
                lifted = lifted.with_gradient_checkpointing_strategy(strategy);
            }
            if old.is_require_grad() { lifted.require_grad() } else { lifted }
        } else {
            new
        };
        Param::from_mapped_value(id, new, mapper)
    }
}

/// AdamW over the whole model at once, on flex.
#[derive(Clone, Debug)]
pub struct WholeAdamW {
    hyper: Hyper,
    states: HashMap<ParamId, Moments>,
}

impl WholeAdamW {
    /// One step with learning rate `lr`: the gradient of each parameter is the sum of its
    /// gradients in `grads` (the workers' parts of the batch). `spread`: over rayon's pool, else
    /// on the calling thread.
    pub fn step<M: Module>(&mut self, lr: f64, module: M, mut grads: Vec<GradientsParams>, spread: bool) -> M {
        let mut gather = Gather { grads: &mut grads, states: &mut self.states, path: Vec::new(), gathered: Vec::new() };
        module.visit(&mut gather);
        let mut gathered = gather.gathered;
        let (hyper, lr) = (self.hyper, lr as f32);
        let mut tasks = Vec::new();
        for Gathered { param, grads, moments, .. } in gathered.iter_mut() {
            let step = Step { hyper, lr, time: (moments.time + 1) as i32 };
            let (first, rest) = grads.split_first_mut().expect("a gathered parameter has a gradient");
            let p = param.as_slice::<f32>().expect("an f32 parameter");
            let rest: Vec<&[f32]> = rest.iter().map(|g| g.as_slice::<f32>().expect("an f32 gradient")).collect();
            let chunks = first
                .storage_mut::<f32>()
                .chunks_mut(CHUNK)
                .zip(p.chunks(CHUNK))
                .zip(moments.moment_1.chunks_mut(CHUNK).zip(moments.moment_2.chunks_mut(CHUNK)));
            for (k, ((grad, p), (m, v))) in chunks.enumerate() {
                let extra = rest.iter().map(|r| &r[k * CHUNK..k * CHUNK + grad.len()]).collect();
                tasks.push(Task { p, grad, extra, m, v, step });
            }
        }
        if spread {
            tasks.into_par_iter().for_each(Task::run);
        } else {
            tasks.into_iter().for_each(Task::run);
        }
        let mut updated = HashMap::with_capacity(gathered.len());
        for Gathered { id, grads, mut moments, .. } in gathered {
            moments.time += 1;
            self.states.insert(id, moments);
            updated.insert(id, grads.into_iter().next().expect("a gathered parameter has a gradient"));
        }
        module.map(&mut Replace { updated })
    }

    /// Writes the state as burn's optimizer record (what `ModuleOptimizer::save` writes for
    /// burn's AdamW).
    pub fn save(&self, path: &Path) -> Result<(), String> {
        let mut tensors = Vec::new();
        let mut scalars = Vec::new();
        let mut paths = Vec::new();
        for (id, m) in &self.states {
            let prefix = id.val().to_string();
            for (name, values) in [("moment_1", &m.moment_1), ("moment_2", &m.moment_2)] {
                let (bytes, shape, dtype) = TensorData::new(values.clone(), m.shape.clone()).into_parts();
                tensors.push(burn_pack::Tensor::new(
                    format!("{prefix}.momentum.{name}"),
                    dtype,
                    shape,
                    Some(id.val()),
                    bytes,
                ));
            }
            scalars.push((format!("{prefix}.__rank"), Scalar::UInt(m.shape.len() as u64)));
            scalars.push((format!("{prefix}.momentum.time"), Scalar::UInt(m.time)));
            paths.push((prefix, m.path.clone()));
        }
        let mut writer = Writer::new(tensors);
        for (key, value) in scalars {
            writer = writer.with_scalar(&key, value);
        }
        for (key, value) in paths {
            writer = writer.with_metadata(&key, &value);
        }
        writer.write_to_file(path).map_err(|e| e.to_string())
    }

    /// Reads the state from burn's optimizer record of an AdamW (ours or burn's).
    pub fn load(mut self, path: &Path) -> Result<WholeAdamW, String> {
        let reader = Reader::from_file(path).map_err(|e| e.to_string())?;
        let (scalars, paths) = (reader.scalars().clone(), reader.metadata().clone());
        // By parameter id: the first and second moments, each with its shape.
        type Read = Option<(Vec<f32>, Vec<usize>)>;
        let mut moments: HashMap<u64, [Read; 2]> = HashMap::new();
        for tensor in reader.into_tensors().map_err(|e| e.to_string())? {
            let (name, dtype, shape, id, bytes) = tensor.into_parts().map_err(|e| e.to_string())?;
            let which = match name.rsplit_once('.').map(|(_, leaf)| leaf) {
                Some("moment_1") => 0,
                Some("moment_2") => 1,
                _ => return Err(format!("holds `{name}`, which AdamW without AMSGrad does not keep")),
            };
            let id = id.ok_or_else(|| format!("`{name}` has no parameter id"))?;
            let values = TensorData::from_bytes(bytes, shape.clone(), dtype)
                .try_to_vec::<f32>()
                .map_err(|e| format!("`{name}`: {e:?}"))?;
            moments.entry(id).or_default()[which] = Some((values, shape.to_vec()));
        }
        self.states.clear();
        for (id, [first, second]) in moments {
            let (Some((moment_1, shape)), Some((moment_2, _))) = (first, second) else {
                return Err(format!("parameter {id} lacks one of its two moments"));
            };
            let time = scalars
                .get(&format!("{id}.momentum.time"))
                .and_then(|t| u64::try_from(*t).ok())
                .ok_or_else(|| format!("parameter {id} has no step count (`{id}.momentum.time`)"))?;
            let path = paths.get(&id.to_string()).cloned().unwrap_or_default();
            self.states.insert(ParamId::from(id), Moments { time, moment_1, moment_2, shape, path });
        }
        Ok(self)
    }
}

/// The training optimizer: AdamW, over the whole model at once on flex ([`WholeAdamW`]), burn's
/// own elsewhere. Both keep burn's optimizer record, so a checkpoint resumes under either.
#[derive(Clone)]
pub enum TrainingOptimizer {
    /// Our AdamW, on flex.
    Whole(WholeAdamW),
    /// One of burn's: its AdamW on other backends or with `MACT_GENERIC_OPS=1` (tests also step
    /// with its SGD).
    Burn(ModuleOptimizer),
}

impl TrainingOptimizer {
    /// AdamW for `config`, for parameters on `device`.
    pub fn new(config: AdamWConfig, device: &Device) -> TrainingOptimizer {
        // The configuration's fields are private; its serialised form is the public view.
        let constants: Constants =
            serde_json::from_value(serde_json::to_value(&config).expect("a serialisable config"))
                .expect("AdamWConfig's fields");
        let ours = !generic_ops()
            && !constants.amsgrad
            && !constants.cautious_weight_decay
            && constants.grad_clipping.is_none()
            && on_flex(device);
        if ours {
            TrainingOptimizer::Whole(WholeAdamW { hyper: constants.hyper, states: HashMap::new() })
        } else {
            TrainingOptimizer::Burn(config.init())
        }
    }

    /// One step with learning rate `lr` on the sum of `grads` (one set per worker), over both
    /// cores when `spread` (say false while another thread keeps one busy: three threads on two
    /// cores slowed T = 5's step).
    pub fn step<M: Module>(&mut self, lr: f64, module: M, grads: Vec<GradientsParams>, spread: bool) -> M {
        match self {
            TrainingOptimizer::Whole(whole) => whole.step(lr, module, grads, spread),
            TrainingOptimizer::Burn(burn) => {
                let mut accumulator = GradientsAccumulator::<M>::new();
                for part in grads {
                    accumulator.accumulate(&module, part);
                }
                burn.step(lr, module, accumulator.grads())
            }
        }
    }

    /// Writes the state (burn's optimizer record) to `path`.
    pub fn save(&self, path: &Path) -> Result<(), String> {
        match self {
            TrainingOptimizer::Whole(whole) => whole.save(path),
            TrainingOptimizer::Burn(burn) => burn.save(path).map_err(|e| e.to_string()),
        }
    }

    /// Reads the state from `path`.
    pub fn load(self, path: &Path) -> Result<TrainingOptimizer, String> {
        Ok(match self {
            TrainingOptimizer::Whole(whole) => TrainingOptimizer::Whole(whole.load(path)?),
            TrainingOptimizer::Burn(burn) => TrainingOptimizer::Burn(burn.load(path).map_err(|e| e.to_string())?),
        })
    }
}

/// burn's AdamW configuration, as the update reads it.
#[derive(Clone, Debug, serde::Deserialize)]
struct Constants {
    #[serde(flatten)]
    hyper: Hyper,
    cautious_weight_decay: bool,
    amsgrad: bool,
    grad_clipping: Option<serde_json::Value>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::{Linear, LinearConfig};
    use tissue_scan_core::rng::Rng;

    #[derive(Module, Debug)]
    struct Net {
        /// 75,250 values: three tasks.
        big: Linear,
        small: Linear,
    }

    fn net(device: &Device) -> Net {
        Net { big: LinearConfig::new(300, 250).init(device), small: LinearConfig::new(3, 2).init(device) }
    }

    /// Gradients for every parameter, drawn from `seed` (the same set for the same seed).
    struct RandomGrads {
        rng: Rng,
        grads: GradientsParams,
    }

    impl ModuleVisitor for RandomGrads {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let shape = param.shape();
            let values: Vec<f32> = (0..shape.num_elements()).map(|_| self.rng.uniform(-0.1, 0.1) as f32).collect();
            self.grads.register::<D>(param.id, Tensor::from_data(TensorData::new(values, shape), &Device::default()));
        }
    }

    /// Two workers' gradients for `module`.
    fn worker_grads(module: &Net, seed: u64) -> Vec<GradientsParams> {
        (0..2)
            .map(|w| {
                let mut visitor = RandomGrads { rng: Rng::new(seed * 2 + w), grads: GradientsParams::new() };
                module.visit(&mut visitor);
                visitor.grads
            })
            .collect()
    }

    /// Every parameter's values, by id.
    struct Values(HashMap<ParamId, Vec<f32>>);

    impl ModuleVisitor for Values {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.0.insert(param.id, param.val().into_data().try_to_vec::<f32>().unwrap());
        }
    }

    fn largest_difference(a: &Net, b: &Net) -> f32 {
        let (mut va, mut vb) = (Values(HashMap::new()), Values(HashMap::new()));
        a.visit(&mut va);
        b.visit(&mut vb);
        assert_eq!(va.0.len(), 4);
        va.0.iter()
            .flat_map(|(id, x)| x.iter().zip(&vb.0[id]).map(|(x, y)| (x - y).abs()).collect::<Vec<_>>())
            .fold(0.0, f32::max)
    }

    /// Three steps on two workers' gradients against burn's AdamW on their sum; then each
    /// optimizer's checkpoint read by the other, and one more step from each agreeing.
    #[test]
    fn whole_adamw_matches_burns_adamw_and_reads_and_writes_its_record() {
        let device = Device::default().autodiff();
        let config = AdamWConfig::new().with_weight_decay(0.01);
        let mut ours = TrainingOptimizer::new(config.clone(), &device);
        assert!(matches!(ours, TrainingOptimizer::Whole(_)), "our update runs on flex");
        let mut theirs = TrainingOptimizer::Burn(config.init());
        // The same parameters (ids and values): neither optimizer writes into a parameter's buffer.
        let mut a = net(&device);
        let mut b = a.clone();
        for step in 0..3 {
            let grads = worker_grads(&a, step);
            a = ours.step(1e-3, a, grads, step % 2 == 0);
            let grads = worker_grads(&b, step);
            b = theirs.step(1e-3, b, grads, true);
            let diff = largest_difference(&a, &b);
            assert!(diff < 1e-6, "step {step}: parameters differ by {diff}");
        }
        assert!(a.big.weight.val().is_require_grad(), "the updated parameter still trains");
        let dir = std::env::temp_dir().join(format!("whole-adamw-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        ours.save(&dir.join("ours.bpk")).unwrap();
        theirs.save(&dir.join("theirs.bpk")).unwrap();
        let ours_from_theirs = TrainingOptimizer::new(config.clone(), &device).load(&dir.join("theirs.bpk")).unwrap();
        let theirs_from_ours = TrainingOptimizer::Burn(config.init()).load(&dir.join("ours.bpk")).unwrap();
        let next =
            |mut optim: TrainingOptimizer, model: &Net| optim.step(1e-3, model.clone(), worker_grads(model, 9), true);
        let (c, d, e) = (next(ours_from_theirs, &a), next(theirs_from_ours, &b), next(ours.clone(), &a));
        for (x, y, what) in [(&c, &e, "ours from burn's record"), (&d, &e, "burn's from our record")] {
            let diff = largest_difference(x, y);
            assert!(diff < 1e-6, "{what}: parameters differ by {diff}");
        }
        let broken = dir.join("broken.bpk");
        std::fs::write(&broken, b"not a record").unwrap();
        assert!(TrainingOptimizer::new(config, &device).load(&broken).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
