//! `scenemotion render`: PNG pictures of scenes with a checkpoint's forecasts.

use std::path::PathBuf;

use scenemotion_evaluation::{EvalError, Forecaster, Options};
use scenemotion_model::Compute;

use crate::shared::device::load_checkpoint;
use crate::shared::evaluation::{GroundTruth, agent_forecasts, run_with_progress};

#[derive(clap::Args)]
pub struct Args {
    /// A checkpoint folder written by `scenemotion train`.
    #[arg(long)]
    checkpoint: PathBuf,
    #[command(flatten)]
    data: GroundTruth,
    /// Folder for the pictures (`<scenario id>.png`).
    #[arg(long)]
    out: PathBuf,
    /// Draw at most this many scenes (0: all).
    #[arg(long, default_value_t = 0)]
    scenes: usize,
    /// Pixels per side, 16 to 8192 (a picture is drawn in memory whole: 200 MB at 8192).
    #[arg(long, default_value_t = 1024, value_parser = clap::value_parser!(u32).range(16..=8192))]
    size: u32,
    /// `cpu` or `wgpu` (a build with the `wgpu` feature): where the model runs.
    #[arg(long, default_value = "cpu")]
    backend: String,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let mut files = args.data.files()?;
    if args.scenes > 0 {
        files.truncate(args.scenes);
    }
    let forecaster = Forecaster::Model(Box::new(load_checkpoint(&args.checkpoint, &args.backend, Compute::default())?));
    let options = Options { batch_scenes: 8, keep_scenarios: true };
    let mut drawn = 0;
    run_with_progress(files, &forecaster, options, "drawing", &mut |s| {
        let (scene, scenario) = (s.scene.expect("a model forecast"), s.scenario.expect("scenarios are kept"));
        let agents = agent_forecasts(&scene);
        let forecasts: Vec<scenemotion_render::Forecast> = agents
            .iter()
            .map(|a| scenemotion_render::Forecast {
                track_id: a.track_id,
                modes: a.modes.iter().map(|(_, score, p)| (*score, p.clone())).collect(),
            })
            .collect();
        let clustered = scenemotion_metrics::interactions::clustered_waypoints(&agents);
        if !crate::shared::is_plain_name(&scenario.scenario_id) {
            return Err(EvalError::Input(format!(
                "scenario {} (record {}): its id cannot name a picture file under --out",
                scenario.scenario_id.escape_debug(),
                s.index
            )));
        }
        // Made with the first picture, so that data the model refuses leaves no folder behind.
        if drawn == 0 {
            std::fs::create_dir_all(&args.out)
                .map_err(|e| EvalError::Input(format!("creating {}: {e}", args.out.display())))?;
        }
        let path = args.out.join(format!("{}.png", scenario.scenario_id));
        let picture = scenemotion_render::Picture {
            scenario: &scenario,
            forecasts: &forecasts,
            clustered: &clustered,
            size: args.size,
        };
        scenemotion_render::write_png(&picture, &path)
            .map_err(|e| EvalError::Input(format!("{}: {e}", path.display())))?;
        drawn += 1;
        Ok(())
    })?;
    println!("wrote {drawn} pictures to {}", args.out.display());
    Ok(())
}
