//! What the training tests share: generated scenes, the tiny model's run config, in-process
//! batch sources and the trained weights' bits.
#![allow(dead_code)] // each test binary uses its own part

use std::path::Path;
use std::sync::atomic::AtomicBool;

use burn::module::{Module, ModuleVisitor, Param};
use burn::prelude::Tensor;

use scenemotion_collective::{Collective, Options, Rendezvous};
use scenemotion_formats::Scenario;
use scenemotion_samples::order::{Sampling, Share};
use scenemotion_samples::{Augmentation, Dims, MemoryScenes, Ranking};
use scenemotion_training::distributed::DataParallel;
use scenemotion_training::{StepReport, TrainConfig, Trainer};
use scenemotion_transport::{BatchSource, InProcess, Plan, Position};

/// burn seeds its CPU backend's generator process-wide: tests that train take turns.
pub static ONE_TRAINER_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

pub fn scenes(n: u64) -> &'static [Scenario] {
    Box::leak((0..n).map(|i| scenemotion_synth::generate(11, i)).collect::<Vec<_>>().into_boxed_slice())
}

pub fn config(out: &Path, extra: &[&str]) -> TrainConfig {
    let mut overrides = vec![
        format!("run.out={:?}", out.display().to_string()),
        "run.seed=5".into(),
        "data.train=[\"generated\"]".into(),
        "data.batch_scenes=2".into(),
        "data.sampling=\"shuffle\"".into(),
        "schedule.joint_epochs=2".into(),
        "schedule.marginal_epochs=1".into(),
        "checkpoint.every_steps=0".into(),
        "optim.lr=1e-3".into(),
        "optim.halve_every_epochs=1".into(),
    ];
    overrides.extend(extra.iter().map(|s| s.to_string()));
    let tiny =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/model-tiny.toml")).unwrap();
    let model: String = tiny.lines().filter(|l| !l.starts_with('#')).map(|l| format!("{l}\n")).collect();
    // Dropout on, so that resuming must also reproduce the random masks.
    TrainConfig::parse(&format!("[model]\n{model}"), &[overrides, vec!["model.dropout=0.1".into()]].concat()).unwrap()
}

pub fn plan(config: &TrainConfig, scenes: usize) -> Plan {
    rank_plan(config, scenes, 0, 1)
}

/// Rank `rank`'s share of a job of `world_size`.
pub fn rank_plan(config: &TrainConfig, scenes: usize, rank: usize, world_size: usize) -> Plan {
    Plan {
        seed: config.run.seed,
        epochs: config.epochs(),
        sampling: Sampling::Shuffle,
        share: Share { rank, world_size, batch_scenes: config.data.batch_scenes },
        dims: Dims::WOMD,
        augmentation: Some(Augmentation::PAPER),
        scenes,
    }
}

pub fn source(config: &TrainConfig, data: &'static [Scenario], from: Position) -> InProcess {
    let scenes = MemoryScenes { scenarios: data, dims: Dims::WOMD, ranking: Ranking::Training };
    InProcess::new(plan(config, data.len()), Box::new(scenes), from)
}

/// Rank `rank`'s batches of a job of `world_size`, from the start.
pub fn rank_source(config: &TrainConfig, data: &'static [Scenario], rank: usize, world_size: usize) -> InProcess {
    let scenes = MemoryScenes { scenarios: data, dims: Dims::WOMD, ranking: Ranking::Training };
    InProcess::new(rank_plan(config, data.len(), rank, world_size), Box::new(scenes), Position::default())
}

/// Every weight's bits, in module order (parameter ids differ between runs, values must not).
pub fn weights(trainer: &Trainer) -> Vec<u32> {
    struct Bits(Vec<u32>);
    impl ModuleVisitor for Bits {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.0.extend(param.val().into_data().iter::<f32>().map(f32::to_bits));
        }
    }
    let mut bits = Bits(Vec::new());
    trainer.model().visit(&mut bits);
    bits.0
}

pub fn losses(trainer: &mut Trainer, source: &mut dyn BatchSource) -> Vec<(u64, u64)> {
    let mut seen = Vec::new();
    trainer
        .run(source, None, &AtomicBool::new(false), &mut |r: &StepReport| seen.push((r.step, r.loss.to_bits())))
        .unwrap();
    seen
}

/// The parameter tensors of the trainer's model (each gets a gradient every step).
pub fn parameter_tensors(trainer: &Trainer) -> u64 {
    struct Count(u64);
    impl ModuleVisitor for Count {
        fn visit_float<const D: usize>(&mut self, _: &Param<Tensor<D>>) {
            self.0 += 1;
        }
    }
    let mut count = Count(0);
    trainer.model().visit(&mut count);
    count.0
}

/// How many all-reduce buckets of at least `bucket_elements` the model's parameters fill, whole
/// parameters in module order.
pub fn buckets(trainer: &Trainer, bucket_elements: usize) -> u64 {
    struct Fill {
        bucket_elements: usize,
        filled: usize,
        full: u64,
    }
    impl ModuleVisitor for Fill {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.filled += param.shape().num_elements();
            if self.filled >= self.bucket_elements {
                (self.full, self.filled) = (self.full + 1, 0);
            }
        }
    }
    let mut fill = Fill { bucket_elements, filled: 0, full: 0 };
    trainer.model().visit(&mut fill);
    fill.full + u64::from(fill.filled > 0)
}

/// Rank `rank` of a two-rank job on this machine, joined through `port`.
pub fn two_rank_job(rank: usize, port: u16, name: &str, hash_every_steps: u64) -> DataParallel {
    let rv = Rendezvous {
        rank,
        world_size: 2,
        local_rank: rank,
        master_addr: "127.0.0.1".into(),
        master_port: port,
        origin: "torchrun",
    };
    let options = Options { bind_host: "127.0.0.1".into(), ..Options::new(name) };
    let collective = Collective::connect(&rv, options).unwrap();
    DataParallel { collective, bucket_elements: 1 << 16, hash_every_steps }
}
