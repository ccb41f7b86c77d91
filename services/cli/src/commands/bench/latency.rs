//! `scenemotion bench latency`: the complete predict step of one scene (agent-centric views
//! built from the decoded scenario, tensors, forward pass, post-processing to world-frame
//! forecasts) by number of focal agents.

use std::path::PathBuf;
use std::time::Instant;

use scenemotion_model::ops::attention::GpuTiles;
use scenemotion_model::precision::Precision;
use scenemotion_model::{Inputs, SceneMotion};
use scenemotion_samples::{AlignedBytes, BatchRef, Dims, Layout, MemoryScenes, Ranking, collate};

use crate::shared::device::load_config;
use crate::shared::numbers;

#[derive(clap::Args)]
pub struct Args {
    /// A WOMD file (its first scenario is used); a generated scene if absent.
    inputs: Vec<String>,
    /// Focal agents (views) per run.
    #[arg(long, value_delimiter = ',', default_value = "2,8,64", value_parser = numbers::count::<usize>)]
    focal: Vec<usize>,
    /// Timed iterations after two warm-up ones.
    #[arg(long, default_value_t = 10, value_parser = numbers::count::<usize>)]
    iterations: usize,
    /// A checkpoint's weights and config; otherwise fresh weights of --config.
    #[arg(long, conflicts_with = "config")]
    checkpoint: Option<PathBuf>,
    /// A model config (TOML); the paper's configuration if absent.
    #[arg(long)]
    config: Option<PathBuf>,
    /// `cpu` or `wgpu`.
    #[arg(long, default_value = "cpu")]
    backend: String,
    /// `f32`, or `f16-mixed` (matrix products and attention in f16, the rest in f32; wgpu only).
    #[arg(long, default_value_t = Precision::F32)]
    precision: Precision,
    /// Also write every figure to this file as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if let Some(path) = &args.json {
        crate::shared::check_writable(path)?;
    }
    let compute = crate::shared::device::compute_for(&args.backend, args.precision, GpuTiles::DEFAULT)?;
    let (model, config, device) = match &args.checkpoint {
        Some(c) => {
            let m = crate::shared::device::load_checkpoint(c, &args.backend, compute)?;
            (m.model, m.config, m.device)
        }
        None => {
            let config = load_config(args.config.as_ref())?;
            let device = crate::shared::device::device_for(&args.backend, 0)?;
            device.seed(0);
            (SceneMotion::new(&config, &device).with_compute(compute), config, device)
        }
    };
    config.reads(&Dims::WOMD)?;
    let s = crate::shared::inputs::first_scenario(&args.inputs)?;
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "all".into());
    let runtime = crate::shared::device::runtime_name(&device);
    println!(
        "scenario {} ({} tracks), backend {} (runtime {runtime}, {}), {threads} CPU threads; views, forward and post-processing, {} iterations after 2 warm-up",
        s.scenario_id,
        s.tracks.len(),
        args.backend,
        args.precision,
        args.iterations
    );
    let mut figures = Vec::new();
    for &focal in &args.focal {
        let dims = Dims { views: focal, ..Dims::WOMD };
        let mut buffer = AlignedBytes::zeroed(Layout::new(dims, 1).total_bytes);
        let mut times = Vec::new();
        for i in 0..args.iterations + 2 {
            let started = Instant::now();
            let mut source = MemoryScenes { scenarios: std::slice::from_ref(&s), dims, ranking: Ranking::Evaluation };
            collate(buffer.as_mut_slice(), dims, &mut source, &[(0, 0)], None, 0, 0)?;
            let batch = BatchRef::parse(buffer.as_slice())?;
            let x = Inputs::from_batch(&batch, &device)?;
            let predictions = scenemotion_model::network::predict::postprocess(&model.forward(&x, &config), &batch)?;
            std::hint::black_box(predictions);
            if i >= 2 {
                times.push(started.elapsed().as_secs_f64() * 1e3);
            }
        }
        let mean = times.iter().sum::<f64>() / times.len() as f64;
        times.sort_by(f64::total_cmp);
        let (p50, p99) = (percentile(&times, 0.5), percentile(&times, 0.99));
        println!("{focal:>3} focal agents: mean {mean:9.1} ms, p50 {p50:9.1} ms, p99 {p99:9.1} ms");
        figures.push(serde_json::json!({ "focal_agents": focal, "mean_ms": mean, "p50_ms": p50, "p99_ms": p99 }));
    }
    if let Some(path) = &args.json {
        let report = serde_json::json!({
            "backend": args.backend,
            "runtime": runtime,
            "precision": args.precision,
            "scenario": s.scenario_id,
            "iterations": args.iterations,
            "predict_step": figures,
        });
        std::fs::write(path, serde_json::to_string_pretty(&report)?)
            .map_err(|e| anyhow::anyhow!("writing {}: {e}", path.display()))?;
    }
    Ok(())
}
