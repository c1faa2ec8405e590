//! What the kernels share: the switch to burn's own ops, the backend check, and flex tensors in
//! and out as f32 slices.

use burn::backend::DispatchDevice;
use burn::nn::PaddingConfig2d;
use burn::prelude::*;
use burn::tensor::TensorData;
use burn_flex::FlexTensor;
use std::borrow::Cow;

/// Whether our kernels are switched off (`MACT_GENERIC_OPS=1`): burn's own ops run everywhere,
/// to measure what the kernels change (speed, and losses within noise) with one binary.
pub fn generic_ops() -> bool {
    static OFF: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *OFF.get_or_init(|| std::env::var("MACT_GENERIC_OPS").is_ok_and(|v| v == "1"))
}

/// Whether `device` runs on flex (the only backend our kernels are written for), with or
/// without autodiff.
pub fn on_flex(device: &Device) -> bool {
    matches!(device.clone().without_autodiff().as_dispatch(), DispatchDevice::Flex(_))
}

/// The padding when it is the same on every side.
pub fn symmetric_padding(padding: &PaddingConfig2d) -> Option<usize> {
    match padding {
        PaddingConfig2d::Explicit(top, left, bottom, right) if top == left && left == bottom && bottom == right => {
            Some(*top)
        }
        PaddingConfig2d::Valid => Some(0),
        _ => None,
    }
}

/// A flex tensor's f32 values in order (borrowed when it is contiguous).
pub fn contiguous(t: &FlexTensor) -> Cow<'_, [f32]> {
    match t.as_slice::<f32>() {
        Some(s) => Cow::Borrowed(s),
        None => Cow::Owned(t.to_contiguous().as_slice::<f32>().expect("an f32 tensor").to_vec()),
    }
}

/// `t` as a contiguous tensor that owns its whole buffer alone, so its storage can be updated
/// in place (itself when it already is, else a copy).
pub fn owned_contiguous(t: FlexTensor) -> FlexTensor {
    let whole = t.layout().contiguous_offsets() == Some((0, t.layout().num_elements()))
        && t.bytes().len() == t.layout().num_elements() * std::mem::size_of::<f32>();
    if t.is_unique() && whole { t } else { tensor(contiguous(&t).into_owned(), &t.layout().shape().to_vec()) }
}

/// A contiguous flex tensor of `shape` over `data`.
pub fn tensor(data: Vec<f32>, shape: &[usize]) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(data, shape.to_vec()))
}

/// Largest absolute difference, relative to the reference's largest magnitude (the kernels'
/// tests against burn's ops).
#[cfg(test)]
pub fn relative_error<const D: usize>(ours: Tensor<D>, reference: Tensor<D>) -> f32 {
    let scale = reference.clone().abs().max().into_scalar::<f32>().max(1e-6);
    (ours - reference).abs().max().into_scalar::<f32>() / scale
}
