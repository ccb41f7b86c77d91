//! The optimizer over a whole module: every parameter with a gradient is taken out of the
//! module, all of them are updated together (`update_all`: one pass on the CPU, a launch per
//! group of parameters on the GPU, where burn's optimizer visits them one at a time), and they
//! are put back. The state is burn's AdamW state, and it is saved in the burnpack layout
//! of burn's `ModuleOptimizer` (`{id}.momentum.*` tensors, `{id}.__rank`, paths as metadata), so
//! each reads the other's files.

use std::collections::{BTreeMap, HashMap};

use burn::module::{ModuleMapper, Param, ParamId};
use burn::optim::{AdamWState, AdaptiveMomentumState, GradientsParams, RecordState, StateSink, StateSource};
use burn::prelude::*;
use burn::tensor::{GradientCheckpointingStrategy, Shape, TensorData};

use super::{FusedAdamW, update_all};

/// A record key: `{id}.__rank` holds a parameter's rank, as burn writes it.
const RANK: &str = "__rank";

/// AdamW over all of a module's parameters at once (see the module's note).
#[derive(Clone, Debug)]
pub struct MultiTensorAdamW {
    config: FusedAdamW,
    states: HashMap<ParamId, Moments>,
    /// The parameters the last step updated, and whether it was their first.
    last_step: Vec<(ParamId, bool)>,
}

/// One parameter's moments, flat, and what its record needs.
#[derive(Clone, Debug)]
struct Moments {
    /// Steps taken.
    time: usize,
    moment_1: Tensor<1>,
    moment_2: Tensor<1>,
    shape: Shape,
    /// Where the parameter is in the module (`encoder.layers.0.weight`).
    path: String,
}

/// A state file that is not one this optimizer can continue from.
#[derive(Debug, thiserror::Error)]
#[error("optimizer state: {0}")]
pub struct StateError(String);

impl MultiTensorAdamW {
    pub fn new(config: FusedAdamW) -> Self {
        MultiTensorAdamW { config, states: HashMap::new(), last_step: Vec::new() }
    }

    /// Updates `module` by one step at `learning_rate` on `grads`; a parameter without a
    /// gradient keeps its value and its moments. With `skip`, a one-element tensor on the device
    /// that is not 0 when the step must not be taken (as PyTorch's fused AdamW takes `found_inf`),
    /// the kernels leave every parameter and moment as it was, and `rewind` then takes back the
    /// step's count, so that no host needs to know before the update is queued.
    ///
    /// The parameters are taken out of `module` for the update, so that nothing else holds them
    /// and the GPU kernel writes them in place: `module` must be the only module holding them
    /// (a clone of it elsewhere makes the kernel copy each first).
    pub fn step<M: Module>(
        &mut self,
        learning_rate: f64,
        module: &mut M,
        mut grads: GradientsParams,
        skip: Option<Tensor<1>>,
    ) {
        let mut take =
            Take { grads: &mut grads, known: &self.states, path: Vec::new(), taken: Vec::new(), placeholder: None };
        // The old module goes when the new one is assigned, and with it the last references to
        // the parameters but those taken.
        *module = module.clone().map(&mut take);
        self.last_step.clear();
        // Parameters are grouped by their step count, which sets the bias corrections: one
        // group, unless some parameter missed a step's gradient.
        let mut groups: BTreeMap<usize, Vec<(Taken, Tensor<1>, Tensor<1>, String)>> = BTreeMap::new();
        for t in take.taken {
            let (time, moment_1, moment_2, path) = match self.states.remove(&t.id) {
                Some(m) => (m.time + 1, m.moment_1, m.moment_2, m.path),
                None => (1, t.grad.zeros_like(), t.grad.zeros_like(), t.path.clone().unwrap_or_default()),
            };
            self.last_step.push((t.id, time == 1));
            groups.entry(time).or_default().push((t, moment_1, moment_2, path));
        }
        let mut updated = HashMap::new();
        for (time, members) in groups {
            let step = self.config.step_scalars(learning_rate, time);
            let (inputs, owners): (Vec<_>, Vec<_>) = members
                .into_iter()
                .map(|(Taken { id, param, grad, shape, context, .. }, m, v, path)| {
                    ([param, grad, m, v], (id, shape, path, context))
                })
                .unzip();
            let results = update_all(inputs, step, skip.clone());
            for ([param, moment_1, moment_2], (id, shape, path, context)) in results.into_iter().zip(owners) {
                self.states.insert(id, Moments { time, moment_1, moment_2, shape: shape.clone(), path });
                updated.insert(id, (param, shape, context));
            }
        }
        *module = module.clone().map(&mut Put { updated });
    }

    /// Takes back the last step's count, for a step its `skip` skipped: its parameters and
    /// moments are as they were, and a parameter it saw first has no state again.
    pub fn rewind(&mut self) {
        for (id, first) in self.last_step.drain(..) {
            if first {
                self.states.remove(&id);
            } else if let Some(moments) = self.states.get_mut(&id) {
                moments.time -= 1;
            }
        }
    }

    /// The state in burn's burnpack layout, tensors in (parameter id, name) order so that the
    /// same state always gives the same bytes.
    pub fn save(&self, path: &std::path::Path) -> Result<(), StateError> {
        let mut tensors = Vec::new();
        let mut scalars = BTreeMap::new();
        let mut paths = BTreeMap::new();
        for (id, moments) in &self.states {
            let prefix = id.val().to_string();
            let mut sink = StateSink::default();
            moments.flatten(&prefix, &mut sink)?;
            scalars.insert(format!("{prefix}.{RANK}"), burn_pack::Scalar::from(moments.shape.num_dims()));
            paths.insert(prefix, moments.path.clone());
            for (name, data) in sink.tensors {
                let (bytes, shape, dtype) = data.into_parts();
                tensors.push(burn_pack::Tensor::new(name, dtype, shape, Some(id.val()), bytes));
            }
            scalars.extend(sink.scalars);
        }
        tensors.sort_by(|a, b| (a.param_id, &a.name).cmp(&(b.param_id, &b.name)));
        let mut writer = burn_pack::Writer::new(tensors).auto_extension(false);
        for (key, value) in &scalars {
            writer = writer.with_scalar(key, *value);
        }
        for (key, value) in &paths {
            writer = writer.with_metadata(key, value);
        }
        writer.write_to_file(path).map_err(|e| StateError(format!("{}: {e}", path.display())))
    }

    /// This optimizer with the state of `path` (written by `save` or by burn's
    /// `ModuleOptimizer`), its tensors on `device`.
    pub fn load(mut self, path: &std::path::Path, device: &Device) -> Result<Self, StateError> {
        let fail = |e: &dyn std::fmt::Display| StateError(format!("{}: {e}", path.display()));
        let reader = burn_pack::Reader::from_file(path).map_err(|e| fail(&e))?;
        let (scalars, paths) = (reader.scalars().clone(), reader.metadata().clone());
        let mut source = StateSource::new(scalars.clone());
        for tensor in reader.into_tensors().map_err(|e| fail(&e))? {
            let (name, dtype, shape, _, bytes) = tensor.into_parts().map_err(|e| fail(&e))?;
            source.insert_tensor(name, TensorData::from_bytes(bytes, shape, dtype));
        }
        let suffix = format!(".{RANK}");
        let device = device.clone().inner();
        let mut states = HashMap::new();
        for (name, value) in &scalars {
            let Some(prefix) = name.strip_suffix(&suffix) else { continue };
            let (Ok(id), Ok(rank)) = (prefix.parse::<u64>(), usize::try_from(*value)) else {
                return Err(fail(&format!("`{name}` is not a parameter's rank")));
            };
            let path = paths.get(prefix).cloned().unwrap_or_default();
            let moments = Moments::unflatten(prefix, rank, path, &mut source, &device)
                .ok_or_else(|| fail(&format!("parameter {prefix}'s moments are missing or of another rank")))?;
            states.insert(ParamId::from(id), moments);
        }
        self.states = states;
        Ok(self)
    }
}

impl Moments {
    fn flatten(&self, prefix: &str, sink: &mut StateSink) -> Result<(), StateError> {
        fn of<const D: usize>(m: &Moments, prefix: &str, sink: &mut StateSink) {
            let dims: [usize; D] = m.shape.dims();
            let momentum =
                AdaptiveMomentumState::new(m.time, m.moment_1.clone().reshape(dims), m.moment_2.clone().reshape(dims));
            AdamWState::new(momentum).state_flatten(prefix, sink);
        }
        match self.shape.num_dims() {
            1 => of::<1>(self, prefix, sink),
            2 => of::<2>(self, prefix, sink),
            3 => of::<3>(self, prefix, sink),
            4 => of::<4>(self, prefix, sink),
            rank => return Err(StateError(format!("parameter {prefix} has rank {rank}, past the 4 this saves"))),
        }
        Ok(())
    }

    fn unflatten(prefix: &str, rank: usize, path: String, source: &mut StateSource, device: &Device) -> Option<Self> {
        fn of<const D: usize>(
            prefix: &str,
            path: String,
            source: &mut StateSource,
            device: &Device,
        ) -> Option<Moments> {
            let AdamWState { momentum } = AdamWState::<D>::state_unflatten(prefix, source, device)?;
            let shape = momentum.moment_1.shape();
            let len = shape.num_elements();
            Some(Moments {
                time: momentum.time,
                moment_1: momentum.moment_1.reshape([len]),
                moment_2: momentum.moment_2.reshape([len]),
                shape,
                path,
            })
        }
        match rank {
            1 => of::<1>(prefix, path, source, device),
            2 => of::<2>(prefix, path, source, device),
            3 => of::<3>(prefix, path, source, device),
            4 => of::<4>(prefix, path, source, device),
            _ => None,
        }
    }
}

/// A parameter taken out of its module for the step, flat, with its flat gradient.
struct Taken {
    id: ParamId,
    param: Tensor<1>,
    grad: Tensor<1>,
    shape: Shape,
    /// Where it is in the module, for a parameter the optimizer has no state of yet (its
    /// state keeps it after).
    path: Option<String>,
    context: Context,
}

/// What autodiff knew of a parameter, put back on its updated value (`Tensor::from_inner`
/// alone would drop it).
struct Context {
    require_grad: bool,
    checkpointing: Option<GradientCheckpointingStrategy>,
}

impl Context {
    fn capture<const D: usize>(parameter: &Tensor<D>) -> Self {
        Context {
            require_grad: parameter.is_require_grad(),
            checkpointing: parameter.gradient_checkpointing_strategy(),
        }
    }

    fn restore<const D: usize>(self, updated: Tensor<D>) -> Tensor<D> {
        let mut parameter = Tensor::from_inner(updated);
        if let Some(strategy) = self.checkpointing {
            parameter = parameter.with_gradient_checkpointing_strategy(strategy);
        }
        if self.require_grad { parameter.require_grad() } else { parameter }
    }
}

/// Takes out every parameter that has a gradient, leaving a one-element stand-in, so that the
/// update holds the only reference to it and the GPU kernel may write it in place.
struct Take<'a> {
    grads: &'a mut GradientsParams,
    known: &'a HashMap<ParamId, Moments>,
    path: Vec<String>,
    taken: Vec<Taken>,
    placeholder: Option<Tensor<1>>,
}

impl ModuleMapper for Take<'_> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_owned());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (id, tensor, mapper) = param.consume();
        let Some(grad) = self.grads.remove::<D>(id) else {
            return Param::from_mapped_value(id, tensor, mapper);
        };
        let context = Context::capture(&tensor);
        let shape = tensor.shape();
        let len = shape.num_elements();
        let device = tensor.device();
        let placeholder = self.placeholder.get_or_insert_with(|| Tensor::empty([1], &device)).clone();
        self.taken.push(Taken {
            id,
            param: tensor.inner().reshape([len]),
            grad: grad.reshape([len]),
            shape,
            path: (!self.known.contains_key(&id)).then(|| self.path.join(".")),
            context,
        });
        Param::from_mapped_value(id, placeholder.reshape([1; D]).autodiff(), mapper)
    }
}

/// Puts the updated parameters back.
struct Put {
    updated: HashMap<ParamId, (Tensor<1>, Shape, Context)>,
}

impl ModuleMapper for Put {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (id, tensor, mapper) = param.consume();
        match self.updated.remove(&id) {
            Some((updated, shape, context)) => {
                Param::from_mapped_value(id, context.restore(updated.reshape(shape.dims::<D>())), mapper)
            }
            None => Param::from_mapped_value(id, tensor, mapper),
        }
    }
}
