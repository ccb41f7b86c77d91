//! `scenemotion bench`: decoding and sample building here, the model, the transport, latency
//! and the all-reduce in their own modules.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use scenemotion_formats::decode_scenario;
use scenemotion_formats::tfrecord::RecordReader;

use crate::shared::inputs::expand;
use crate::shared::numbers;

mod allreduce;
mod latency;
mod model;
mod placement;
mod transport;

#[derive(clap::Subcommand)]
pub enum Bench {
    /// WOMD scenario decoding on one core: scenarios/s and MB/s, from memory and from the file.
    Decode(DecodeArgs),
    /// Sample building on one core (8 agent-centric views a scene) and the bytes a scene takes,
    /// from WOMD shards or AV2 scenario folders.
    Samples(SamplesArgs),
    /// The model: forward latency by focal agents, training-step time, scenes/s and memory (device memory on a GPU).
    Model(model::Args),
    /// Batches from a worker process to a trainer process: iceoryx2 shared memory against a Unix socket.
    Transport(transport::Args),
    /// The complete predict step of one scene (views, forward, post-processing) by focal agents.
    Latency(latency::Args),
    /// The ring all-reduce of a gradient-sized buffer between ranks on this machine.
    Allreduce(allreduce::Args),
}

#[derive(clap::Args)]
pub struct DecodeArgs {
    /// WOMD TFRecord shards (files, folders or globs).
    #[arg(required = true)]
    inputs: Vec<String>,
    /// Seconds to run each measurement.
    #[arg(long, default_value_t = 3.0, value_parser = numbers::positive)]
    seconds: f64,
}

#[derive(clap::Args)]
pub struct SamplesArgs {
    /// WOMD TFRecord shards or AV2 scenario folders (files, folders or globs; one dataset).
    #[arg(required = true)]
    inputs: Vec<String>,
    /// Seconds to run each measurement.
    #[arg(long, default_value_t = 3.0, value_parser = numbers::positive)]
    seconds: f64,
}

pub fn run(bench: Bench) -> anyhow::Result<()> {
    match bench {
        Bench::Decode(args) => decode(args),
        Bench::Samples(args) => samples(args),
        Bench::Transport(args) => transport::run(args),
        Bench::Model(args) => model::run(args),
        Bench::Allreduce(args) => allreduce::run(args),
        Bench::Latency(args) => latency::run(args),
    }
}

/// The processor, the vector extensions it has and those the CPU kernels take in this build,
/// printed with every bench's figures (the CPU figures differ by kind of processor).
fn processor() -> String {
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = cpuinfo
        .lines()
        .find_map(|l| l.strip_prefix("model name").and_then(|rest| rest.split_once(':')).map(|(_, m)| m.trim()))
        .unwrap_or(std::env::consts::ARCH);
    let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
    format!(
        "processor: {model}, {cpus} CPUs; vector extensions: {}; CPU kernels: {}",
        vector_extensions(),
        scenemotion_model::cpu_vector_kernels()
    )
}

#[cfg(target_arch = "x86_64")]
fn vector_extensions() -> String {
    let probed = [
        ("avx2", is_x86_feature_detected!("avx2")),
        ("fma", is_x86_feature_detected!("fma")),
        ("f16c", is_x86_feature_detected!("f16c")),
        ("avx512f", is_x86_feature_detected!("avx512f")),
        ("avx512bw", is_x86_feature_detected!("avx512bw")),
        ("avx512vl", is_x86_feature_detected!("avx512vl")),
    ];
    let with: Vec<&str> = probed.iter().filter(|(_, on)| *on).map(|(name, _)| *name).collect();
    let without: Vec<&str> = probed.iter().filter(|(_, on)| !*on).map(|(name, _)| *name).collect();
    if without.is_empty() { with.join(" ") } else { format!("{} (no {})", with.join(" "), without.join(" ")) }
}

#[cfg(target_arch = "aarch64")]
fn vector_extensions() -> String {
    let sve = std::arch::is_aarch64_feature_detected!("sve");
    format!("neon{}", if sve { " sve" } else { " (no sve)" })
}

#[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
fn vector_extensions() -> String {
    "not probed on this architecture".to_owned()
}

/// Runs `pass` until `seconds` have passed (after one warm-up pass); returns passes and time.
fn repeat(seconds: f64, mut pass: impl FnMut() -> anyhow::Result<()>) -> anyhow::Result<(u64, Duration)> {
    pass()?;
    let started = Instant::now();
    let mut passes = 0;
    while started.elapsed().as_secs_f64() < seconds {
        pass()?;
        passes += 1;
    }
    Ok((passes, started.elapsed()))
}

fn decode(args: DecodeArgs) -> anyhow::Result<()> {
    let files: Vec<PathBuf> = expand(&args.inputs)?;
    let mut records: Vec<Vec<u8>> = Vec::new();
    for file in &files {
        let mut reader = RecordReader::open(file)?;
        while let Some(record) = reader.next() {
            records.push(record?.data.to_vec());
        }
    }
    anyhow::ensure!(!records.is_empty(), "no records to decode");
    let bytes: usize = records.iter().map(Vec::len).sum();
    let report = |label: &str, passes: u64, elapsed: Duration| {
        let seconds = elapsed.as_secs_f64();
        let scenarios = passes as f64 * records.len() as f64;
        println!(
            "{label:<28} {:>9.1} scenarios/s {:>8.1} MB/s  ({:.3} ms per scenario, 1 core)",
            scenarios / seconds,
            passes as f64 * bytes as f64 / seconds / 1e6,
            seconds * 1e3 / scenarios
        );
    };
    println!(
        "{} records, {:.2} MB in {} files, mean {:.0} KB per scenario",
        records.len(),
        bytes as f64 / 1e6,
        files.len(),
        bytes as f64 / records.len() as f64 / 1e3
    );
    let (passes, elapsed) = repeat(args.seconds, || {
        for record in &records {
            std::hint::black_box(decode_scenario(record)?);
        }
        Ok(())
    })?;
    report("decode (from memory)", passes, elapsed);
    let (passes, elapsed) = repeat(args.seconds, || {
        for file in &files {
            let mut reader = RecordReader::open(file)?;
            while let Some(record) = reader.next() {
                std::hint::black_box(decode_scenario(record?.data)?);
            }
        }
        Ok(())
    })?;
    report("read + CRC + decode (file)", passes, elapsed);
    Ok(())
}

/// Argoverse 2 scenes: each folder's parquet and map JSON read, then its views built.
fn av2_samples(folders: &[PathBuf], seconds: f64) -> anyhow::Result<()> {
    use scenemotion_samples::{AlignedBytes, Dims, Layout, MemoryScenes, Ranking, collate};
    let dims = Dims::AV2;
    let mut buffer = AlignedBytes::zeroed(Layout::new(dims, 1).total_bytes);
    let (passes, elapsed) = repeat(seconds, || {
        for dir in folders {
            let a = scenemotion_formats::av2::read_scenario_dir(dir)?;
            let scenarios = std::slice::from_ref(&a.scenario);
            let mut source = MemoryScenes { scenarios, dims, ranking: Ranking::Training };
            collate(buffer.as_mut_slice(), dims, &mut source, &[(0, 0)], None, 0, 0)?;
        }
        Ok(())
    })?;
    let scenes = passes as f64 * folders.len() as f64;
    let seconds = elapsed.as_secs_f64();
    println!(
        "{} AV2 scenario folders: {:.1} scenes/s on 1 core ({:.2} ms a scene: parquet and map JSON read, 8 views built)",
        folders.len(),
        scenes / seconds,
        seconds * 1e3 / scenes
    );
    Ok(())
}

fn samples(args: SamplesArgs) -> anyhow::Result<()> {
    use scenemotion_samples::{AlignedBytes, Dims, Layout, MemoryScenes, Ranking, collate};
    let sources = crate::shared::inputs::sources(&args.inputs)?;
    let folders: Vec<PathBuf> = sources
        .iter()
        .filter_map(|s| match s {
            crate::shared::inputs::Source::Av2Scenario(p) => Some(p.clone()),
            crate::shared::inputs::Source::Shard(_) => None,
        })
        .collect();
    if !folders.is_empty() {
        anyhow::ensure!(folders.len() == sources.len(), "give WOMD shards or AV2 scenario folders, not both");
        return av2_samples(&folders, args.seconds);
    }
    let files: Vec<PathBuf> = expand(&args.inputs)?;
    let mut scenarios = Vec::new();
    for file in &files {
        for item in scenemotion_formats::ScenarioReader::open(file)? {
            scenarios.push(item?.1);
        }
    }
    anyhow::ensure!(!scenarios.is_empty(), "no scenarios");
    let dims = Dims::WOMD;
    let mut buffer = AlignedBytes::zeroed(Layout::new(dims, 1).total_bytes);
    let mut source = MemoryScenes { scenarios: &scenarios, dims, ranking: Ranking::Training };
    let (passes, elapsed) = repeat(args.seconds, || {
        for i in 0..scenarios.len() {
            collate(buffer.as_mut_slice(), dims, &mut source, &[(0, i)], None, 0, 0)?;
        }
        Ok(())
    })?;
    let scenes = passes as f64 * scenarios.len() as f64;
    let seconds = elapsed.as_secs_f64();
    let per_scene = Layout::bytes_per_scene(dims);
    println!(
        "{} scenarios: {:.1} scenes/s on 1 core ({:.2} ms a scene of 8 views)",
        scenarios.len(),
        scenes / seconds,
        seconds * 1e3 / scenes
    );
    println!(
        "batch layout: {per_scene} bytes a scene ({:.1} KB a view); a batch of 28 scenes: {:.1} MB",
        per_scene as f64 / dims.views as f64 / 1024.0,
        Layout::new(dims, 28).total_bytes as f64 / 1e6
    );
    Ok(())
}
