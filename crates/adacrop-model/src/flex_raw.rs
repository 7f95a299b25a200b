//! Raw access to flex tensors for the handwritten CPU kernels ([`crate::conv`],
//! [`crate::norm`]): their `f32` values as a slice and back.

use std::borrow::Cow;

use burn::backend::ops::FloatTensorOps;
use burn::backend::{Flex, TensorMetadata, tensor::FloatTensor};
use burn::tensor::{DType, TensorData};

/// The values of an `f32` flex tensor in row-major order and its shape (`None` for another
/// dtype; a strided tensor is made contiguous first).
pub(crate) fn flex_f32(t: &FloatTensor<Flex>) -> Option<(Cow<'_, [f32]>, Vec<usize>)> {
    if t.dtype() != DType::F32 {
        return None;
    }
    let dims = t.shape().as_slice().to_vec();
    let values = match t.as_slice::<f32>() {
        Some(s) => Cow::Borrowed(s),
        None => Cow::Owned(t.to_contiguous().as_slice::<f32>()?.to_vec()),
    };
    Some((values, dims))
}

/// A flex tensor of `values` with `shape`, on the device of `like`.
pub(crate) fn flex_tensor(
    values: Vec<f32>,
    shape: &[usize],
    like: &FloatTensor<Flex>,
) -> FloatTensor<Flex> {
    Flex::float_from_data(TensorData::new(values, shape.to_vec()), &like.device())
}
