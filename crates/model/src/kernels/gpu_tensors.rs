//! What every GPU kernel module needs of burn's Cube tensors: new f32 buffers, the address
//! width and size of a launch, and a tensor of one's own to write in place.

use burn::tensor::Shape;
use burn_cubecl::kernel::into_contiguous;
use burn_cubecl::ops::numeric::empty_device_dtype;
use burn_cubecl::tensor::CubeTensor;
use cubecl::calculate_cube_count_elemwise;
use cubecl::prelude::{AddressType, CubeCount, CubeDim};

/// An uninitialised f32 tensor on `like`'s device.
pub fn empty_f32(like: &CubeTensor, shape: impl Into<Shape>) -> CubeTensor {
    empty_device_dtype(like.client.clone(), like.device.clone(), shape.into(), burn::tensor::DType::F32)
}

/// The address type a kernel reading these f32 tensors needs (64-bit past 4 GB).
pub fn address_type(tensors: &[&CubeTensor]) -> AddressType {
    tensors.iter().map(|t| (*t).clone().binding().required_address_type(4)).max().unwrap_or_default()
}

/// A launch of one thread per item, `items` of them, on `like`'s device.
pub fn elementwise_launch(like: &CubeTensor, items: usize) -> (CubeCount, CubeDim) {
    let dim = CubeDim::new(&like.client, items);
    (calculate_cube_count_elemwise(&like.client, items, dim), dim)
}

/// `t`, contiguous and in a buffer nothing else holds, to be written in place: copied first
/// when something else still holds it.
pub fn owned(t: CubeTensor) -> CubeTensor {
    let t = into_contiguous(t);
    if t.can_mut() && t.is_contiguous_buffer() { t } else { t.copy() }
}
