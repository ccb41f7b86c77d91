//! Several tensors read back to the host with every read started before the first is waited
//! on. On a GPU each started read is already on the device's queue (a copy into a staging
//! buffer and its map), so later reads are in flight while the host works on the first. burn's
//! `into_data` blocks, or on a GPU defers the copy to the first access of the bytes, so neither
//! starts a second read early. On the CPU backend a read is a copy, made in turn.

use std::time::Instant;

use burn::prelude::*;
use burn::tensor::TensorData;

/// Reads every tensor of `tensors` back, all started at once, and hands each to `each` in
/// order as it arrives: its index, its values and when the wait for it began.
///
/// # Panics
/// When the device fails, as burn's `into_data` does.
pub fn read_in_turn<const D: usize>(tensors: Vec<Tensor<D>>, mut each: impl FnMut(usize, TensorData, Instant)) {
    let sources: Vec<Source<D>> = tensors.into_iter().map(Source::of).collect();
    let started: Vec<Started<'_, D>> = sources.iter().map(Source::start).collect();
    for (k, read) in started.into_iter().enumerate() {
        let waiting = Instant::now();
        each(k, read.wait(), waiting);
    }
}

/// A tensor to read: one on a GPU runtime, whose copy can be queued, or another.
enum Source<const D: usize> {
    Tensor(Tensor<D>),
    #[cfg(feature = "wgpu")]
    Cube(burn_cubecl::tensor::CubeTensor),
}

/// A read as started: queued on the GPU, or still to be made.
enum Started<'a, const D: usize> {
    Later(&'a Tensor<D>),
    #[cfg(feature = "wgpu")]
    Queued(std::pin::Pin<Box<dyn Future<Output = Result<TensorData, String>> + Send + 'a>>),
}

impl<const D: usize> Source<D> {
    fn of(tensor: Tensor<D>) -> Self {
        #[cfg(feature = "wgpu")]
        {
            use burn::backend::{BackendTensor, DispatchTensor, DispatchTensorKind};
            let DispatchTensor { kind, autodiff } = tensor.into_dispatch();
            match kind {
                DispatchTensorKind::Cube(BackendTensor::Float(cube)) => {
                    Source::Cube(burn_cubecl::kernel::into_contiguous_aligned(cube))
                }
                kind => Source::Tensor(Tensor::from_dispatch(DispatchTensor { kind, autodiff })),
            }
        }
        #[cfg(not(feature = "wgpu"))]
        Source::Tensor(tensor)
    }

    /// Queues the copy of a GPU tensor (the call flushes the queue before it returns).
    fn start(&self) -> Started<'_, D> {
        match self {
            Source::Tensor(tensor) => Started::Later(tensor),
            #[cfg(feature = "wgpu")]
            Source::Cube(t) => {
                let (shape, dtype) = (t.meta.shape().clone(), t.dtype);
                let descriptor = cubecl::server::CopyDescriptor::new(
                    t.handle.clone().binding(),
                    shape.clone(),
                    t.meta.strides().clone(),
                    t.elem_size(),
                );
                let read = t.client.read_one_tensor_async(descriptor);
                Started::Queued(Box::pin(async move {
                    read.await.map(|bytes| TensorData::from_bytes(bytes, shape, dtype)).map_err(|e| e.to_string())
                }))
            }
        }
    }
}

impl<const D: usize> Started<'_, D> {
    fn wait(self) -> TensorData {
        match self {
            Started::Later(tensor) => tensor.clone().into_data(),
            #[cfg(feature = "wgpu")]
            Started::Queued(read) => cubecl::future::block_on(read)
                .unwrap_or_else(|e| panic!("reading a tensor back from the device failed: {e}")),
        }
    }
}
