//! Forward latency for one scene with 2, 8 and 64 focal agents, and the trainer's step time
//! (the input upload, forward, backward, clipping, AdamW: `Trainer::step`) with its memory and
//! its host-device crossings for 1 and 4 scenes (or any list), on the CPU or a GPU: peak
//! resident memory on the CPU, the device allocator's peak reservation on a GPU. With `--runs`, every figure comes with the spread of its
//! runs' medians; with `--trace`, the steps' timelines go to a Chrome-trace file.

use std::path::PathBuf;
use std::time::Instant;

use scenemotion_formats::Scenario;
use scenemotion_model::ops::attention::GpuTiles;
use scenemotion_model::precision::Precision;
use scenemotion_model::{Compute, Inputs, ProductCount, SceneMotion};
use scenemotion_samples::{AlignedBytes, BatchRef, Dims, Layout, MemoryScenes, Ranking, collate};
use scenemotion_training::config::{BackendConfig, CheckpointConfig};
use scenemotion_training::timeline::{Traced, chrome_trace};
use scenemotion_training::{TrainConfig, Trainer};

use super::placement;
use crate::shared::device::load_config;
use crate::shared::inputs::first_scenario;
use crate::shared::memory::peak_rss;
use crate::shared::numbers;

#[derive(clap::Args)]
pub struct Args {
    /// WOMD scenarios to build the inputs from (the first is used); a generated scene if absent.
    inputs: Vec<String>,
    /// A model config (TOML); the paper's configuration if absent.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Focal agents of the forward-latency runs (the flag alone: none).
    #[arg(long, value_delimiter = ',', num_args = 0.., default_value = "2,8,64", value_parser = numbers::count::<usize>)]
    focal: Vec<usize>,
    /// Scenes of the training-step runs (the flag alone: none).
    #[arg(long, value_delimiter = ',', num_args = 0.., default_value = "1,4", value_parser = numbers::count::<usize>)]
    train_scenes: Vec<usize>,
    /// Timed iterations of a run, after one warm-up per size.
    #[arg(long, default_value_t = 3, value_parser = numbers::count::<usize>)]
    iterations: usize,
    /// Runs of `--iterations` each, back to back: every figure is then printed with the spread
    /// of its runs' medians, which tells a slow spell of the machine from a slow change.
    #[arg(long, default_value_t = 1, value_parser = numbers::count::<usize>)]
    runs: usize,
    /// `cpu` (flex) or `wgpu` (needs a build with the `wgpu` feature).
    #[arg(long, default_value = "cpu")]
    backend: String,
    /// GPU index for `wgpu`.
    #[arg(long, default_value_t = 0)]
    device_index: usize,
    /// The GPU attention kernels' blocks, ROWSxCOLS: threads (queries or keys) per workgroup and
    /// rows of each tile staged in shared memory.
    #[arg(long, default_value_t = GpuTiles::DEFAULT)]
    attention_tiles: GpuTiles,
    /// `f32`, or `f16-mixed` (matrix products and attention in f16, the rest in f32; wgpu only).
    #[arg(long, default_value_t = Precision::F32)]
    precision: Precision,
    /// Also write every figure to this file as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write the timed training steps' timelines to this file as Chrome-trace JSON (open it in
    /// Perfetto or chrome://tracing): forward, backward, clipping, the optimizer, and each read
    /// back, where the host waits for the device.
    #[arg(long)]
    trace: Option<PathBuf>,
}

fn batch(scenarios: &[Scenario], views: usize) -> anyhow::Result<AlignedBytes> {
    let dims = Dims { views, ..Dims::WOMD };
    let mut bytes = AlignedBytes::zeroed(Layout::new(dims, scenarios.len()).total_bytes);
    let mut source = MemoryScenes { scenarios, dims, ranking: Ranking::Training };
    let picks: Vec<(u64, usize)> = (0..scenarios.len()).map(|i| (i as u64, i)).collect();
    collate(bytes.as_mut_slice(), dims, &mut source, &picks, None, 0, 0)?;
    Ok(bytes)
}

/// The device allocator's peak reservation over the steps, in bytes.
#[derive(Clone, Copy, Default)]
struct DevicePeaks {
    reserved: u64,
}

impl DevicePeaks {
    /// The peak with the allocator's reservation now; None on the CPU backend. burn's GPU
    /// allocator keeps the pages it needed until a cleanup, so the reservation read after a
    /// step has the step's peak.
    fn read(self, device: &burn::prelude::Device) -> Option<Self> {
        device.memory_pool_usage().map(|usage| DevicePeaks { reserved: self.reserved.max(usage.bytes_reserved) })
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// One figure's timed iterations, 1 to runs x iterations (0 is the warm-up), in the order they
/// ran, and where the host ran each run: the cache-line round trip between two CPUs as the run
/// starts, and the host's steal over the run. The warm-up counts the CPU kernels' matrix
/// products, the same in every iteration.
struct Runs {
    iterations: usize,
    warm_up_products: ProductCount,
    times_ms: Vec<f64>,
    ticks: Option<placement::CpuTicks>,
    round_trip_ns: Vec<Option<f64>>,
    steal: Vec<Option<f64>>,
}

impl Runs {
    fn new(iterations: usize) -> Self {
        Runs {
            iterations,
            warm_up_products: ProductCount::default(),
            times_ms: Vec::new(),
            ticks: None,
            round_trip_ns: Vec::new(),
            steal: Vec::new(),
        }
    }

    /// How iteration `i` computes: as `compute`, with the warm-up's matrix products counted.
    fn compute(&self, i: usize, compute: &Compute) -> Compute {
        match i {
            0 => compute.clone().counting_into(self.warm_up_products.clone()),
            _ => compute.clone(),
        }
    }

    /// The CPU kernels' matrix products in an iteration (none on a GPU).
    fn flops(&self) -> Option<u64> {
        Some(self.warm_up_products.flops()).filter(|&flops| flops > 0)
    }

    /// What an iteration would take if its products ran at `rate` (FLOP/s) and nothing else ran.
    fn floor_ms(&self, rate: Option<f64>) -> Option<f64> {
        self.flops().zip(rate).map(|(flops, rate)| flops as f64 / rate * 1e3)
    }

    /// ", matrix products 16.57 GFLOP, 70.8 ms at the least" on the CPU.
    fn products(&self, rate: Option<f64>) -> String {
        match (self.flops(), self.floor_ms(rate)) {
            (Some(flops), Some(floor)) => {
                format!(", matrix products {:.2} GFLOP, {floor:.1} ms at the least", flops as f64 / 1e9)
            }
            _ => String::new(),
        }
    }

    /// Before iteration `i`: a run starts at every `iterations`-th timed one.
    fn before(&mut self, i: usize) {
        if i > 0 && (i - 1).is_multiple_of(self.iterations) {
            self.round_trip_ns.push(placement::cache_line_round_trip().map(|(_, _, t)| t * 1e9));
            self.ticks = placement::CpuTicks::now();
        }
    }

    /// After iteration `i`, which took `ms`: kept unless it was the warm-up; a run may end.
    fn after(&mut self, i: usize, ms: f64) {
        if i == 0 {
            return;
        }
        self.times_ms.push(ms);
        if i.is_multiple_of(self.iterations) {
            self.steal.push(placement::steal_since(self.ticks));
        }
    }

    fn median(&self) -> f64 {
        median(self.times_ms.clone())
    }

    fn run_medians(&self) -> Vec<f64> {
        self.times_ms.chunks(self.iterations).map(|run| median(run.to_vec())).collect()
    }

    /// ", 3 run medians 310.2-317.9 ms (spread 2.5 %)" with more than one run, then per run
    /// the host's steal and the cache-line round trip (", host steal 0 / 31 / 2 %, cache-line
    /// round trip 90 / 510 / 88 ns"; "?" where unknown).
    fn spread(&self) -> String {
        let medians = self.run_medians();
        let mut text = String::new();
        if medians.len() > 1 {
            let (low, high) = medians.iter().fold((f64::INFINITY, 0.0f64), |(l, h), &m| (l.min(m), h.max(m)));
            text += &format!(
                ", {} run medians {low:.1}-{high:.1} ms (spread {:.1} %)",
                medians.len(),
                (high / low - 1.0) * 100.0
            );
        }
        let each = |values: &[Option<f64>]| {
            values
                .iter()
                .map(|v| v.map_or_else(|| "?".to_owned(), |v| format!("{v:.0}")))
                .collect::<Vec<_>>()
                .join(" / ")
        };
        text + &format!(", host steal {} %, cache-line round trip {} ns", each(&self.steal), each(&self.round_trip_ns))
    }
}

pub fn run(args: Args) -> anyhow::Result<()> {
    for path in args.json.iter().chain(&args.trace) {
        crate::shared::check_writable(path)?;
    }
    let config = load_config(args.config.as_ref())?;
    config.reads(&Dims::WOMD)?;
    if !args.train_scenes.is_empty() && config.future != Dims::WOMD.future {
        anyhow::bail!(
            "the training step's targets are WOMD's {} future steps but the config has model.future = {}: \
             give --train-scenes alone to time forward passes only",
            Dims::WOMD.future,
            config.future
        );
    }
    let s = first_scenario(&args.inputs)?;
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "all".into());
    let tiles =
        if args.backend == "cpu" { String::new() } else { format!(", attention tiles {}", args.attention_tiles) };
    anyhow::ensure!(
        args.backend != "cpu" || args.device_index == 0,
        "--device-index {} picks a GPU, and the cpu backend has none: drop it, or run with --backend wgpu",
        args.device_index
    );
    let device = crate::shared::device::device_for(&args.backend, args.device_index)?;
    let runtime = crate::shared::device::runtime_name(&device);
    println!("{}", super::processor());
    println!(
        "scenario {} ({} tracks), backend {} (runtime {runtime}){tiles}, {threads} CPU threads",
        s.scenario_id,
        s.tracks.len(),
        args.backend
    );
    // The CPU kernels' best rate, to print with each figure the least time its products take.
    let product_rate = (args.backend == "cpu").then(scenemotion_model::cpu_product_rate);
    if let Some(rate) = product_rate {
        println!(
            "CPU matrix products: up to {:.0} GFLOP/s on {} threads ([256, 256] x [256, 256], operands in cache)",
            rate / 1e9,
            rayon::current_num_threads()
        );
    }
    let compute = crate::shared::device::compute_for(&args.backend, args.precision, args.attention_tiles)?;
    device.seed(0);
    let mut model = SceneMotion::new(&config, &device);
    let mut forward_figures = Vec::new();
    for &focal in &args.focal {
        let bytes = batch(std::slice::from_ref(&s), focal)?;
        let x = Inputs::from_batch(&BatchRef::parse(bytes.as_slice())?, &device)?;
        let mut runs = Runs::new(args.iterations);
        for i in 0..=args.runs * args.iterations {
            runs.before(i);
            model = model.with_compute(runs.compute(i, &compute));
            let started = Instant::now();
            model.forward(&x, &config).trajectories.into_data();
            runs.after(i, started.elapsed().as_secs_f64() * 1e3);
        }
        let mean = runs.times_ms.iter().sum::<f64>() / runs.times_ms.len() as f64;
        let median = runs.median();
        println!(
            "forward, 1 scene, {focal:>2} focal agents: mean {mean:8.1} ms, median {median:8.1} ms{}{}",
            runs.spread(),
            runs.products(product_rate)
        );
        forward_figures.push(serde_json::json!({
            "focal_agents": focal,
            "mean_ms": mean,
            "median_ms": median,
            "run_medians_ms": runs.run_medians(),
            "run_steal_percent": runs.steal,
            "run_round_trip_ns": runs.round_trip_ns,
            "product_flops": runs.flops(),
            "product_floor_ms": runs.floor_ms(product_rate),
        }));
    }
    drop(model);
    let mut step_figures = Vec::new();
    let mut traced = Vec::new();
    let train_config = TrainConfig {
        model: config.clone(),
        backend: BackendConfig {
            name: args.backend.clone(),
            attention_tiles: args.attention_tiles,
            precision: args.precision,
            ..BackendConfig::default()
        },
        checkpoint: CheckpointConfig { every_steps: 0, ..CheckpointConfig::default() },
        ..TrainConfig::default()
    };
    for &scenes in &args.train_scenes {
        // Each size starts from what the last one left: its model and moments freed, its pages
        // returned, so the reservation measured is this size's own.
        device.memory_cleanup();
        let mut trainer = Trainer::new(train_config.clone(), &device, None);
        trainer.trace(true);
        let scenarios = vec![s.clone(); scenes];
        let bytes = batch(&scenarios, config.views_per_scene)?;
        let step_batch = BatchRef::parse(bytes.as_slice())?;
        let mut optimizer_times = Vec::new();
        let mut peaks = DevicePeaks::default().read(&device);
        let mut runs = Runs::new(args.iterations);
        let mut transfers = None;
        let mut timelines = Traced { name: format!("training step, {scenes} scene(s)"), steps: Vec::new() };
        for i in 0..=args.runs * args.iterations {
            runs.before(i);
            trainer.set_compute(runs.compute(i, &compute));
            let started = Instant::now();
            let report = trainer.step(std::slice::from_ref(&step_batch))?;
            let ms = started.elapsed().as_secs_f64() * 1e3;
            peaks = peaks.and_then(|p| p.read(&device));
            if i > 0 {
                let optimizer_us: f64 =
                    report.timeline.iter().filter(|s| s.name == "optimizer").map(|s| s.duration_us).sum();
                optimizer_times.push(optimizer_us / 1e3);
                transfers = Some(report.transfers);
                if args.trace.is_some() {
                    timelines.steps.push((report.step, report.timeline));
                }
            }
            runs.after(i, ms);
        }
        traced.push(timelines);
        let transfers = transfers.unwrap_or_default();
        let (step_ms, adamw_ms) = (runs.median(), median(optimizer_times));
        let scenes_per_second = scenes as f64 / (step_ms / 1e3);
        let memory = match peaks {
            Some(p) => format!("device memory reserved at peak {:.2} GB", p.reserved as f64 / 1e9),
            None => format!("peak RSS so far {:.2} GB", peak_rss().unwrap_or(0) as f64 / 1e9),
        };
        println!(
            "training step (forward, backward, clipping, AdamW), {scenes} scene(s) x {} agents: median {step_ms:8.1} ms (AdamW {adamw_ms:.1} ms){}{}, {scenes_per_second:.2} scenes/s, {memory}",
            config.views_per_scene,
            runs.spread(),
            runs.products(product_rate),
        );
        println!(
            "  a step's host-device crossings besides its inputs: {} read back ({} B), {} uploaded ({} B)",
            transfers.readbacks, transfers.bytes_to_host, transfers.uploads, transfers.bytes_to_device
        );
        step_figures.push(serde_json::json!({
            "scenes": scenes,
            "views": scenes * config.views_per_scene,
            "median_ms": step_ms,
            "run_medians_ms": runs.run_medians(),
            "run_steal_percent": runs.steal,
            "run_round_trip_ns": runs.round_trip_ns,
            "adamw_median_ms": adamw_ms,
            "scenes_per_second": scenes_per_second,
            "readbacks_per_step": transfers.readbacks,
            "bytes_to_host_per_step": transfers.bytes_to_host,
            "uploads_per_step": transfers.uploads,
            "bytes_to_device_per_step": transfers.bytes_to_device,
            "device_reserved_peak_bytes": peaks.map(|p| p.reserved),
            "peak_rss_bytes": peak_rss(),
            "product_flops": runs.flops(),
            "product_floor_ms": runs.floor_ms(product_rate),
        }));
    }
    if let Some(path) = &args.trace {
        std::fs::write(path, serde_json::to_string(&chrome_trace(&traced))?)
            .map_err(|e| anyhow::anyhow!("writing {}: {e}", path.display()))?;
        let steps: usize = traced.iter().map(|t| t.steps.len()).sum();
        println!("timelines of {steps} steps written to {}", path.display());
    }
    if let Some(path) = &args.json {
        let figures = serde_json::json!({
            "backend": args.backend,
            "runtime": runtime,
            "cpu_kernels": scenemotion_model::cpu_vector_kernels(),
            "cpu_product_rate_flops": product_rate,
            "attention_tiles": args.attention_tiles,
            "precision": args.precision,
            "scenario": s.scenario_id,
            "tracks": s.tracks.len(),
            "iterations": args.iterations,
            "runs": args.runs,
            "forward": forward_figures,
            "training_step": step_figures,
        });
        std::fs::write(path, serde_json::to_string_pretty(&figures)?)
            .map_err(|e| anyhow::anyhow!("writing {}: {e}", path.display()))?;
    }
    Ok(())
}
