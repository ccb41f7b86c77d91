//! `scenemotion interactions`: the waypoint-cluster interaction analysis of a checkpoint.

use std::path::PathBuf;

use scenemotion_evaluation::{Forecaster, Options};
use scenemotion_metrics::interactions::{SceneInteractions, analyse_scene, table};
use scenemotion_model::Compute;

use crate::shared::device::load_checkpoint;
use crate::shared::evaluation::{GroundTruth, agent_forecasts, report_timing, run_with_progress};
use crate::shared::numbers;

#[derive(clap::Args)]
pub struct Args {
    /// A checkpoint folder written by `scenemotion train`.
    #[arg(long)]
    checkpoint: PathBuf,
    #[command(flatten)]
    data: GroundTruth,
    /// Seed of the random mode reassignment.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 8, value_parser = numbers::count::<usize>)]
    batch_scenes: usize,
    #[arg(long, default_value = "cpu")]
    backend: String,
    /// The table and, per scene, the agent pairs that cluster, as JSON.
    #[arg(long)]
    json: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let forecaster = Forecaster::Model(Box::new(load_checkpoint(&args.checkpoint, &args.backend, Compute::default())?));
    let options = Options { batch_scenes: args.batch_scenes, keep_scenarios: false };
    let mut scenes: Vec<SceneInteractions> = Vec::new();
    let timing = run_with_progress(args.data.files()?, &forecaster, options, "clustering", &mut |s| {
        let scene = s.scene.expect("a model forecasts every focal agent");
        let mut rng = scenemotion_rng::Rng::for_item(args.seed, s.index as u64);
        scenes.push(analyse_scene(&scene.scenario_id, &agent_forecasts(&scene), &mut |n| rng.int(0, n - 1)));
        Ok(())
    })?;
    report_timing(&timing, &forecaster);
    let t = table(&scenes);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&serde_json::json!({ "table": t, "scenes": scenes }))?);
        return Ok(());
    }
    println!(
        "agents with clustered waypoints ({} agents in {} scenes; DBSCAN eps 2.5 m, min 2):",
        t.agents,
        scenes.len()
    );
    for (name, value) in [
        ("all modes merged", t.all_modes_merged),
        ("top-1 mode", t.top_1),
        ("top-3 modes", t.top_3),
        ("top-6 modes", t.top_6),
        ("avg within modes", t.avg_within_modes),
        ("avg random mode per trajectory", t.avg_random_mode_per_trajectory),
    ] {
        println!("  {name:<32} {value:>6.2} %");
    }
    for s in scenes.iter().filter(|s| !s.pairs.is_empty()) {
        println!("  scenario {}: {:?}", s.scenario_id, s.pairs);
    }
    Ok(())
}
