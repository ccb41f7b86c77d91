//! Validation shared by the ranks of a job: each forecasts its share of the scenes once, for
//! the loss and the official metrics both, and the ranks' sums and metric accumulators are
//! merged through the collective, so that every rank reports what one rank validating every
//! scene reports.

use scenemotion_training::{Trainer, ValidationReport};

mod common;
use common::{ONE_TRAINER_AT_A_TIME, config, two_rank_job};

fn relative(a: f64, b: f64) -> f64 {
    (a - b).abs() / a.abs().max(1e-12)
}

#[test]
fn two_ranks_validate_half_the_scenes_each_and_report_what_one_rank_reports() {
    let _turn = ONE_TRAINER_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let shard = dir.path().join("validation.tfrecord");
    scenemotion_synth::write_shard(&shard, 23, 0..11, None).unwrap();
    let val = format!("data.val=[{:?}]", shard.display().to_string());
    // 11 scenes in batches of 3: rank 0 takes 6 scenes, rank 1 takes 5.
    let c = config(dir.path(), &[&val, "validation.batch_scenes=3"]);
    let set = || scenemotion_training::run::validation_set(&c, &|_, _| {}).unwrap().unwrap();
    let device = burn::prelude::Device::flex();

    let one: ValidationReport = Trainer::new(c.clone(), &device, None).validate(&mut set()).unwrap();
    assert_eq!(one.scenes, 11);

    let port = scenemotion_collective::free_fixed_port().unwrap();
    let trainers: Vec<_> = (0..2).map(|_| Trainer::new(c.clone(), &device, None)).collect();
    let ranks: Vec<_> = trainers
        .into_iter()
        .enumerate()
        .map(|(rank, trainer)| {
            let mut set = set();
            std::thread::spawn(move || {
                let mut trainer = trainer.with_data_parallel(two_rank_job(rank, port, "validation", 0)).unwrap();
                trainer.validate(&mut set).unwrap()
            })
        })
        .collect();
    let reports: Vec<ValidationReport> = ranks.into_iter().map(|r| r.join().unwrap()).collect();
    assert_eq!(reports[0], reports[1], "every rank reports the same");
    let two = &reports[0];
    assert_eq!((two.scenes, two.agents), (one.scenes, one.agents));
    // The ranks' f64 sums cross the collective whole; each batch's loss parts are f32 sums, and
    // the ranks' batches are other groupings of the scenes.
    for (name, a, b) in [
        ("loss", one.loss, two.loss),
        ("minADE", one.min_ade, two.min_ade),
        ("minFDE", one.min_fde, two.min_fde),
        ("constant velocity ADE", one.constant_velocity_ade, two.constant_velocity_ade),
    ] {
        assert!(relative(a, b) < 1e-6, "{name}: one rank {a}, two ranks {b}");
    }
    let names: Vec<&str> = one.official.iter().map(|(n, _)| n.as_str()).collect();
    assert!(names.contains(&"waymo/mAP") && names.contains(&"constant_velocity/waymo/mAP"), "{names:?}");
    assert_eq!(names, two.official.iter().map(|(n, _)| n.as_str()).collect::<Vec<_>>());
    // The official metrics' running sums are f64, added in another order.
    let mut worst = 0f64;
    for ((name, a), (_, b)) in one.official.iter().zip(&two.official) {
        worst = worst.max((a - b).abs());
        assert!((a - b).abs() <= 1e-12 * a.abs().max(1.0), "{name}: one rank {a}, two ranks {b}");
    }
    eprintln!(
        "11 scenes, one rank against two: loss {} / {}, waymo/mAP {:.6}; official figures differ by at most {worst:.1e}",
        one.loss,
        two.loss,
        one.official.iter().find(|(n, _)| n == "waymo/mAP").unwrap().1
    );
}
