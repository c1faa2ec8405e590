//! Our own CPU kernels for the ops where flex 0.22 falls back to burn's generic decompositions
//! or stays on one thread at our sizes, written as burn backend-extension ops with their own
//! backward. Each has a public entry point that takes the same module burn would and falls back
//! to burn's own op where the kernel does not apply (another backend, groups, dilation, ...), so
//! the model's records and behaviour do not depend on which path ran.

pub mod conv;
pub mod norm;
pub mod pool;

use burn::backend::DispatchDevice;
use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2d;
use burn::nn::norm::BatchNorm;
use burn::nn::pool::MaxPool2d;
use burn::prelude::*;
use burn::tensor::TensorData;
use burn_flex::FlexTensor;
use conv::ConvBackend;
use norm::NormBackend;
use pool::PoolBackend;
use std::borrow::Cow;

/// Whether our kernels are switched off (`MACT_GENERIC_OPS=1`): burn's own ops run everywhere,
/// to measure what the kernels change (speed, and losses within noise) with one binary.
pub fn generic_ops() -> bool {
    static OFF: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *OFF.get_or_init(|| std::env::var("MACT_GENERIC_OPS").is_ok_and(|v| v == "1"))
}

/// Whether `device` runs on flex (the only backend our kernels are written for), with or
/// without autodiff.
fn on_flex(device: &Device) -> bool {
    matches!(device.clone().without_autodiff().as_dispatch(), DispatchDevice::Flex(_))
}

/// The padding when it is the same on every side.
fn symmetric_padding(padding: &PaddingConfig2d) -> Option<usize> {
    match padding {
        PaddingConfig2d::Explicit(top, left, bottom, right) if top == left && left == bottom && bottom == right => {
            Some(*top)
        }
        PaddingConfig2d::Valid => Some(0),
        _ => None,
    }
}

/// The padding of `conv` when [`conv`]'s gemm kernel applies to it and `x`, else `None`.
fn gemm_padding(conv: &Conv2d, x: &Tensor<4>) -> Option<usize> {
    let [kh, kw] = conv.kernel_size;
    let padding = symmetric_padding(&conv.padding);
    let supported = !generic_ops()
        && kh == kw
        && conv.stride[0] == conv.stride[1]
        && conv.dilation == [1, 1]
        && conv.groups == 1
        && x.dtype() == burn::tensor::DType::F32
        && on_flex(&x.device());
    padding.filter(|_| supported)
}

/// `conv.forward(x)`, through [`conv`]'s gemm kernel where it applies.
pub fn conv2d(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    let Some(padding) = gemm_padding(conv, &x) else {
        return conv.forward(x);
    };
    let out = Tensor::<4>::from_dispatch(<burn::backend::Dispatch as ConvBackend>::conv2d_gemm(
        x.into_dispatch(),
        conv.weight.val().into_dispatch(),
        conv.stride[0],
        padding,
    ));
    match &conv.bias {
        Some(bias) => out + bias.val().reshape([1, -1, 1, 1]),
        None => out,
    }
}

/// The padding of `pool` when [`pool`]'s kernel applies to it and `x`, else `None`.
fn fast_max_pool_padding(pool: &MaxPool2d, x: &Tensor<4>) -> Option<usize> {
    let [kh, kw] = pool.kernel_size;
    let supported = !generic_ops()
        && kh == kw
        && pool.stride[0] == pool.stride[1]
        && pool.dilation == [1, 1]
        && !pool.ceil_mode
        && x.dtype() == burn::tensor::DType::F32
        && on_flex(&x.device());
    symmetric_padding(&pool.padding).filter(|&p| supported && p < kh)
}

#[cfg(test)]
fn fast_max_pool_applies(pool: &MaxPool2d, x: &Tensor<4>) -> bool {
    fast_max_pool_padding(pool, x).is_some()
}

/// `pool.forward(x)`, through [`pool`]'s kernel where it applies.
pub fn max_pool2d(pool: &MaxPool2d, x: Tensor<4>) -> Tensor<4> {
    let Some(padding) = fast_max_pool_padding(pool, &x) else {
        return pool.forward(x);
    };
    Tensor::from_dispatch(<burn::backend::Dispatch as PoolBackend>::max_pool2d_fast(
        x.into_dispatch(),
        pool.kernel_size[0],
        pool.stride[0],
        padding,
    ))
}

/// Whether [`batch_norm`] runs our fused kernel: training mode (as burn decides it) on flex.
fn fused_batch_norm_applies(bn: &BatchNorm, x: &Tensor<4>) -> bool {
    let training = x.device().is_autodiff() && bn.training.is_enabled();
    training && !generic_ops() && x.dtype() == burn::tensor::DType::F32 && on_flex(&x.device())
}

/// `bn.forward(x)`, through [`norm`]'s fused kernel in training mode (the running statistics
/// updated as burn's `BatchNorm` does).
pub fn batch_norm(bn: &BatchNorm, x: Tensor<4>) -> Tensor<4> {
    if !fused_batch_norm_applies(bn, &x) {
        return bn.forward(x);
    }
    let (output, mean, var) = <burn::backend::Dispatch as NormBackend>::batch_norm_train_fused(
        x.into_dispatch(),
        bn.gamma.val().into_dispatch(),
        bn.beta.val().into_dispatch(),
        bn.epsilon,
    );
    let (mean, var) = (Tensor::<1>::from_dispatch(mean), Tensor::<1>::from_dispatch(var));
    let device = mean.device();
    let update = |state: &burn::module::RunningState<Tensor<1>>, batch: Tensor<1>| {
        let running = state.value_sync().to_device(&device);
        state.update(running.mul_scalar(1.0 - bn.momentum).add(batch.detach().mul_scalar(bn.momentum)).detach());
    };
    update(&bn.running_mean, mean);
    update(&bn.running_var, var);
    Tensor::from_dispatch(output)
}

/// A flex tensor's f32 values in order (borrowed when it is contiguous).
fn contiguous(t: &FlexTensor) -> Cow<'_, [f32]> {
    match t.as_slice::<f32>() {
        Some(s) => Cow::Borrowed(s),
        None => Cow::Owned(t.to_contiguous().as_slice::<f32>().expect("an f32 tensor").to_vec()),
    }
}

/// A contiguous flex tensor of `shape` over `data`.
fn tensor(data: Vec<f32>, shape: &[usize]) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(data, shape.to_vec()))
}
