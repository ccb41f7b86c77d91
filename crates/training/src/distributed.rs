//! Data-parallel training across trainer processes: parameters start equal (broadcast from
//! rank 0), each rank computes gradients on its own batch with the loss normalised by the
//! counts of all ranks' batches, the gradients are summed over the ring, so every rank makes
//! the update of the union of the batches. A periodic hash checks that parameters stay equal.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::prelude::*;
use scenemotion_collective::Collective;

/// A trainer's link to its peers.
pub struct DataParallel {
    pub collective: Collective,
    /// Gradient elements per all-reduce bucket (copying the next bucket out of the device
    /// overlaps the reduction of the previous one).
    pub bucket_elements: usize,
    /// Compare parameter hashes across ranks every this many steps (0: never).
    pub hash_every_steps: u64,
}

impl DataParallel {
    pub fn rank(&self) -> usize {
        self.collective.rank
    }

    pub fn world_size(&self) -> usize {
        self.collective.world_size
    }
}

struct Flatten(Vec<f32>);

impl ModuleVisitor for Flatten {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let data = param.val().into_data();
        match data.as_slice::<f32>() {
            Ok(values) => self.0.extend_from_slice(values),
            Err(_) => self.0.extend(data.iter::<f32>()),
        }
    }
}

/// Every parameter's values, in module order.
pub fn flatten_params<M: Module>(module: &M) -> Vec<f32> {
    let mut f = Flatten(Vec::with_capacity(module.num_params()));
    module.visit(&mut f);
    f.0
}

struct Load<'a> {
    values: &'a [f32],
    at: usize,
}

impl ModuleMapper for Load<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        param.map(|t| {
            let shape = t.shape();
            let len = shape.num_elements();
            let values = self.values[self.at..self.at + len].to_vec();
            self.at += len;
            let loaded = Tensor::from_data(TensorData::new(values, shape), &t.device());
            if t.is_require_grad() { loaded.require_grad() } else { loaded }
        })
    }
}

/// `module` with its parameters set from `values` (as `flatten_params` wrote them).
pub fn load_params<M: Module>(module: M, values: &[f32]) -> M {
    assert_eq!(values.len(), module.num_params(), "a parameter buffer of another model");
    module.map(&mut Load { values, at: 0 })
}

/// FNV-1a over the bits of every parameter, in module order.
pub fn params_hash<M: Module>(module: &M) -> u64 {
    flatten_params(module).iter().fold(0xcbf2_9ce4_8422_2325u64, |h, v| {
        v.to_bits().to_le_bytes().iter().fold(h, |h, b| (h ^ u64::from(*b)).wrapping_mul(0x0100_0000_01b3))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use scenemotion_model::{ModelConfig, SceneMotion};

    #[test]
    fn parameters_flatten_and_load_back_in_module_order() {
        let device = Device::flex().autodiff();
        device.seed(1);
        let a = SceneMotion::new(&ModelConfig::tiny(), &device);
        device.seed(2);
        let b = SceneMotion::new(&ModelConfig::tiny(), &device);
        let values = flatten_params(&a);
        assert_ne!(values, flatten_params(&b));
        let b = load_params(b, &values);
        assert_eq!(flatten_params(&b), values);
        assert_eq!(params_hash(&a), params_hash(&b));
    }
}
