//! A Polyak (exponential moving) average of the network's weights over training, the weights
//! that are validated, kept and evaluated when `ema_decay > 0`.
//!
//! Why: the policy's rollout score swings by 10-40 points between checkpoints a few hundred steps
//! apart (validation checks of one run, DAgger's warm-started rounds) while the loss barely
//! moves; an average over the last stretch of training is one policy instead of a draw.

use super::model::Mact;
use burn::module::{ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::prelude::*;
use std::collections::HashMap;

/// The average's decay at optimizer step `step` (1-based): `(1 + t) / (10 + t)`, at most `max`.
/// Early on it follows the weights closely (a fresh average is mostly the init), later it
/// averages over roughly the last ninth of the steps taken, until `max` caps the horizon at
/// `1 / (1 - max)` steps.
pub fn decay_at(max: f64, step: u64) -> f64 {
    let t = step as f64;
    ((1.0 + t) / (10.0 + t)).min(max)
}

/// The average: a copy of the network in inference mode whose float parameters (BatchNorm's
/// running statistics among them) are averaged.
#[derive(Clone)]
pub struct Ema {
    /// The averaged network (taken out during an update only, so that it owns its buffers and
    /// they are updated in place).
    model: Option<Mact>,
}

impl Ema {
    /// An average that starts at `model`'s weights.
    pub fn new(model: &Mact) -> Ema {
        Ema { model: Some(model.valid()) }
    }

    /// An average that continues from `average` (a checkpoint's).
    pub fn resumed(average: Mact) -> Ema {
        Ema { model: Some(average) }
    }

    /// The averaged network.
    pub fn model(&self) -> &Mact {
        self.model.as_ref().expect("an average between updates")
    }

    /// One step of the average towards `current` (the network after optimizer step `step`).
    pub fn update(&mut self, current: &Mact, max_decay: f64, step: u64) {
        let mut values = Values(HashMap::new());
        current.valid().visit(&mut values);
        let decay = decay_at(max_decay, step);
        let average = self.model.take().expect("an average between updates");
        self.model = Some(average.map(&mut Towards { values: values.0, weight: 1.0 - decay }));
    }
}

/// Every float parameter's value by id, flattened.
struct Values(HashMap<ParamId, Tensor<1>>);

impl ModuleVisitor for Values {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let value = param.val();
        let n = value.shape().num_elements();
        self.0.insert(param.id, value.reshape([n]));
    }
}

/// Moves each parameter `weight` of the way towards its value in `values`.
struct Towards {
    values: HashMap<ParamId, Tensor<1>>,
    weight: f64,
}

impl ModuleMapper for Towards {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let Some(target) = self.values.remove(&param.id) else { return param };
        let weight = self.weight;
        param.map(|average| {
            let target: Tensor<D> = target.reshape(average.shape());
            crate::learn::kernels::lerp(average, target, weight)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::config::Preset;

    fn floats(model: &Mact) -> Vec<f32> {
        struct All(Vec<f32>);
        impl ModuleVisitor for All {
            fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
                self.0.extend(param.val().into_data().convert::<f32>().try_to_vec::<f32>().unwrap());
            }
        }
        let mut all = All(Vec::new());
        model.visit(&mut all);
        all.0
    }

    #[test]
    fn the_decay_warms_up_and_is_capped() {
        assert!((decay_at(0.999, 1) - 2.0 / 11.0).abs() < 1e-12);
        assert!((decay_at(0.999, 890) - 0.99).abs() < 1e-12);
        assert_eq!(decay_at(0.999, 100_000), 0.999);
    }

    /// Two networks of the same config (the same parameter ids): the average moves from the
    /// first towards the second by exactly one minus the decay, parameter by parameter.
    #[test]
    fn an_update_moves_each_parameter_one_minus_decay_of_the_way() {
        let device = Device::default();
        let config = Preset::Cpu.model(2, 3, false);
        device.seed(1);
        let start = config.init(&device);
        device.seed(2);
        // (a second init with the first's ids: the average matches parameters by id)
        let other = start.clone().map(&mut Reinit { device: device.clone() });
        let mut ema = Ema::new(&start);
        ema.update(&other, 0.999, 1);
        let (a, b, avg) = (floats(&start), floats(&other), floats(ema.model()));
        assert_eq!(a.len(), avg.len());
        let w = 1.0 - decay_at(0.999, 1) as f32;
        let moved = a.iter().zip(&b).filter(|(x, y)| x != y).count();
        assert!(moved > a.len() / 2, "the second network differs ({moved} of {})", a.len());
        for ((x, y), m) in a.iter().zip(&b).zip(&avg) {
            assert!((m - (x + (y - x) * w)).abs() <= 1e-5 * (1.0 + x.abs() + y.abs()), "{m} from {x} towards {y}");
        }
    }

    /// Replaces every float parameter by fresh noise of its shape, keeping its id.
    struct Reinit {
        device: Device,
    }

    impl ModuleMapper for Reinit {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let device = self.device.clone();
            param.map(|t| Tensor::random(t.shape(), burn::tensor::Distribution::Normal(0.0, 1.0), &device))
        }
    }
}
