//! The training step's crossings between host and device, counted at the one place they happen:
//! every tensor that the step reads back or uploads goes through [`Transfers`], besides the
//! input batch (uploaded once per micro-batch by `Inputs::from_batch`). On the CPU backend a
//! crossing is a copy between burn's tensors and the host's buffers; on a GPU each read back is
//! a wait for the device's queue to drain.

use burn::prelude::*;
use std::time::Instant;

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct Transfers {
    pub readbacks: u64,
    pub bytes_to_host: u64,
    pub uploads: u64,
    pub bytes_to_device: u64,
}

impl Transfers {
    /// `tensor`'s values on the host.
    pub fn read<const D: usize>(&mut self, tensor: Tensor<D>) -> TensorData {
        let data = tensor.into_data();
        self.readbacks += 1;
        self.bytes_to_host += data.bytes().len() as u64;
        data
    }

    /// Reads `tensors` back, every read started before the first is waited on (on a GPU the
    /// later ones are then in flight while `each` works on the first), handing each to `each`
    /// in order with its index and when the wait for it began.
    pub fn read_in_turn<const D: usize>(
        &mut self,
        tensors: Vec<Tensor<D>>,
        mut each: impl FnMut(usize, TensorData, Instant),
    ) {
        scenemotion_model::readback::read_in_turn(tensors, |k, data, waiting| {
            self.readbacks += 1;
            self.bytes_to_host += data.bytes().len() as u64;
            each(k, data, waiting);
        });
    }

    /// A tensor of `data` on `device`.
    pub fn upload<const D: usize>(&mut self, data: TensorData, device: &Device) -> Tensor<D> {
        self.uploads += 1;
        self.bytes_to_device += data.bytes().len() as u64;
        Tensor::from_data(data, device)
    }

    /// The first value of a tensor as f64 (NaN for an empty one).
    pub fn read_scalar(&mut self, tensor: Tensor<1>) -> f64 {
        f64::from(self.read(tensor).iter::<f32>().next().unwrap_or(f32::NAN))
    }
}
