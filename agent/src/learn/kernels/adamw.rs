//! AdamW with each parameter's update in one pass, in place.
//!
//! burn's AdamW runs about twelve tensor ops per parameter (two moment updates, bias corrections,
//! square root, division, decay, step), each a pass over the parameter with a fresh buffer, on
//! one thread after the workers have finished: ~6% of a T = 5 step's CPU time and ~10% of a
//! T = 1 step's wall time. The same arithmetic in f32, in one pass over buffers it owns. The state is
//! burn's own `AdamWState`, so checkpoints and `--resume` are unchanged.

use burn::backend::tensor::FloatTensor;
use burn::backend::{Backend, Flex, backend_extension};
use burn::optim::{AdamW, AdamWConfig, AdamWState, AdaptiveMomentumState, LearningRate, ModuleOptimizer, Optimizer};
use burn::prelude::*;
use burn_flex::FlexTensor;

use super::flex::{contiguous, generic_ops, on_flex, owned_contiguous};

/// The constants of burn's AdamW configuration that the fused update uses.
#[derive(Clone, Copy, Debug, serde::Deserialize)]
pub struct Hyper {
    beta_1: f32,
    beta_2: f32,
    epsilon: f32,
    weight_decay: f32,
}

/// The constants of one update.
#[derive(Clone, Copy, Debug)]
pub struct Step {
    hyper: Hyper,
    lr: f32,
    /// 1-based step count (bias correction).
    time: i32,
}

/// `(param, m, v)` after one step with gradient `g`, in place, on the calling thread: the other
/// core is building the next step's input by then (see `learn::step`), and splitting the update
/// over both measured slower (4.3 against 5.6 ms a step at T = 1, 5 and 15).
fn update(p: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32], s: Step) {
    let Hyper { beta_1, beta_2, epsilon, weight_decay } = s.hyper;
    let (c1, c2) = (1.0 - beta_1.powi(s.time), 1.0 - beta_2.powi(s.time));
    let decay = 1.0 - s.lr * weight_decay;
    for (((p, m), v), &g) in p.iter_mut().zip(m.iter_mut()).zip(v.iter_mut()).zip(g) {
        *m = *m * beta_1 + g * (1.0 - beta_1);
        *v = *v * beta_2 + g * g * (1.0 - beta_2);
        let delta = (*m / c1) / ((*v / c2).sqrt() + epsilon);
        *p = *p * decay - delta * s.lr;
    }
}

/// The fused update as a backend extension (flex only: the optimizer sees tensors without
/// autodiff).
#[backend_extension(Flex)]
pub trait AdamWBackend: Backend {
    /// `(param, moment_1, moment_2)` after one step (the moments are zeros before the first).
    fn adamw_fused(
        param: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        moment_1: FloatTensor<Self>,
        moment_2: FloatTensor<Self>,
        step: Step,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
}

impl AdamWBackend for Flex {
    fn adamw_fused(
        param: FlexTensor,
        grad: FlexTensor,
        moment_1: FlexTensor,
        moment_2: FlexTensor,
        step: Step,
    ) -> (FlexTensor, FlexTensor, FlexTensor) {
        // In place where the tensors own their buffers (the usual case), else on copies.
        let (mut p, mut m, mut v) = (owned_contiguous(param), owned_contiguous(moment_1), owned_contiguous(moment_2));
        update(p.storage_mut(), m.storage_mut(), v.storage_mut(), &contiguous(&grad), step);
        (p, m, v)
    }
}

/// burn's AdamW configuration, as the fused update reads it.
#[derive(Clone, Debug, serde::Deserialize)]
struct Constants {
    #[serde(flatten)]
    hyper: Hyper,
    cautious_weight_decay: bool,
    amsgrad: bool,
    grad_clipping: Option<serde_json::Value>,
}

/// burn's AdamW (its configuration and state) with the fused update on flex.
#[derive(Clone)]
pub struct FusedAdamW {
    constants: Constants,
    burn: AdamW,
}

impl FusedAdamW {
    /// The optimizer for `config`. AMSGrad, cautious decay and gradient clipping stay on burn's
    /// own path (the fused update does not do them).
    pub fn init(config: AdamWConfig) -> ModuleOptimizer {
        ModuleOptimizer::from(FusedAdamW::new(config))
    }

    fn new(config: AdamWConfig) -> FusedAdamW {
        // The configuration's fields are private; its serialised form is the public view.
        let constants = serde_json::from_value(serde_json::to_value(&config).expect("a serialisable config"))
            .expect("AdamWConfig's fields");
        FusedAdamW { constants, burn: config.build() }
    }

    fn fused_applies<const D: usize>(&self, tensor: &Tensor<D>) -> bool {
        let c = &self.constants;
        !generic_ops()
            && !c.amsgrad
            && !c.cautious_weight_decay
            && c.grad_clipping.is_none()
            && !tensor.device().is_autodiff()
            && tensor.dtype() == burn::tensor::DType::F32
            && on_flex(&tensor.device())
    }
}

impl Optimizer for FusedAdamW {
    type State<const D: usize> = AdamWState<D>;

    fn step<const D: usize>(
        &self,
        lr: LearningRate,
        tensor: Tensor<D>,
        grad: Tensor<D>,
        state: Option<AdamWState<D>>,
    ) -> (Tensor<D>, Option<AdamWState<D>>) {
        if !self.fused_applies(&tensor) {
            return self.burn.step(lr, tensor, grad, state);
        }
        let (time, m, v) = match state {
            Some(s) => (s.momentum.time + 1, s.momentum.moment_1, s.momentum.moment_2),
            None => (1, tensor.zeros_like(), tensor.zeros_like()),
        };
        let step = Step { hyper: self.constants.hyper, lr: lr as f32, time: time as i32 };
        let (p, m, v) = <burn::backend::Dispatch as AdamWBackend>::adamw_fused(
            tensor.into_dispatch(),
            grad.into_dispatch(),
            m.into_dispatch(),
            v.into_dispatch(),
            step,
        );
        let momentum = AdaptiveMomentumState {
            time,
            moment_1: Tensor::from_dispatch(m),
            moment_2: Tensor::from_dispatch(v),
            max_moment_2: None,
        };
        (Tensor::from_dispatch(p), Some(AdamWState { momentum }))
    }

    fn to_device<const D: usize>(state: AdamWState<D>, device: &Device) -> AdamWState<D> {
        <AdamW as Optimizer>::to_device(state, device)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    /// Three steps of the fused update against burn's AdamW on the same gradients: parameters and
    /// both moments agree, on a large parameter and a small one.
    #[test]
    fn fused_adamw_matches_burns_steps_and_state() {
        let device = Device::default();
        let config = AdamWConfig::new().with_weight_decay(0.01);
        let ours = FusedAdamW::new(config.clone());
        let hyper = ours.constants.hyper;
        assert_eq!((hyper.beta_1, hyper.epsilon, hyper.weight_decay), (0.9, 1e-5, 0.01));
        let theirs = config.build();
        for len in [100_005, 37] {
            let start = Tensor::<1>::random([len], Distribution::Normal(0.0, 1.0), &device);
            assert!(ours.fused_applies(&start), "our update runs");
            let (mut a, mut b) = (start.clone(), start);
            let (mut sa, mut sb) = (None, None);
            for step in 0..3 {
                let grad = Tensor::<1>::random([len], Distribution::Normal(0.0, 0.1 * (step + 1) as f64), &device);
                (a, sa) = ours.step(1e-3, a, grad.clone(), sa);
                (b, sb) = theirs.step(1e-3, b, grad, sb);
                let (ma, mb) = (sa.as_ref().unwrap(), sb.as_ref().unwrap());
                let diff = |x: Tensor<1>, y: Tensor<1>| (x - y).abs().max().into_scalar::<f32>();
                assert!(diff(a.clone(), b.clone()) < 1e-6, "params, len {len} step {step}");
                assert!(diff(ma.momentum.moment_1.clone(), mb.momentum.moment_1.clone()) < 1e-7, "m, len {len}");
                assert!(diff(ma.momentum.moment_2.clone(), mb.momentum.moment_2.clone()) < 1e-8, "v, len {len}");
                assert_eq!(ma.momentum.time, mb.momentum.time);
            }
        }
    }
}
