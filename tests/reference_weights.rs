//! Weights to and from the authors' PyTorch SceneMotion through the CLI: `model import` of
//! their Lightning checkpoint, state dict and safetensors (the fixture their code wrote,
//! tests/fixtures/reference), `model export --names reference`, and what takes an imported
//! checkpoint: eval, submit, render, bench, verify and fine-tuning with `train --resume`.

use std::path::{Path, PathBuf};
use std::process::Command;

use scenemotion_e2e::{generated_splits, run, run_ok, scenemotion_bin, shared_data, womd_sample, workspace_root};
use scenemotion_model::weights::read_reference;

fn fixture(name: &str) -> PathBuf {
    workspace_root().join("tests/fixtures/reference").join(name)
}

fn s(path: &Path) -> &str {
    path.to_str().unwrap()
}

/// `scenemotion model import --from FROM --out OUT [--config CONFIG]`.
fn import_args<'a>(from: &'a Path, out: &'a Path, config: Option<&'a Path>) -> Vec<&'a str> {
    let mut args = vec!["model", "import", "--from", s(from), "--out", s(out)];
    if let Some(config) = config {
        args.extend(["--config", s(config)]);
    }
    args
}

#[test]
fn reference_weights_go_through_scenemotion_and_back_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let imported = dir.path().join("imported");
    let out = run_ok(&import_args(&fixture("scene_motion.ckpt"), &imported, Some(&fixture("model.toml"))));
    assert!(out.contains("a Lightning checkpoint, prefix `model.`): 120 tensors, 38289 parameters"), "{out}");
    assert!(out.contains("left out 2 tensors") && out.contains("pre_processing.1.history_step_ohe"), "{out}");
    assert!(run_ok(&["model", "verify", s(&imported)]).contains(": ok"));

    // Under the reference's names, every tensor of their state dict comes back exactly.
    let reference = dir.path().join("reference.safetensors");
    run_ok(&["model", "export", "--checkpoint", s(&imported), "--out", s(&reference), "--names", "reference"]);
    let theirs = read_reference(&fixture("scene_motion.pt"), None).unwrap().tensors;
    let exported = read_reference(&reference, None).unwrap();
    assert_eq!(exported.prefix, "");
    assert_eq!(exported.tensors, theirs);

    // Ours -> reference names -> ours: the same bytes.
    let ours = dir.path().join("ours.safetensors");
    run_ok(&["model", "export", "--checkpoint", s(&imported), "--out", s(&ours)]);
    let again = dir.path().join("again");
    let out = run_ok(&import_args(&reference, &again, Some(&fixture("model.toml"))));
    assert!(out.contains("(safetensors)"), "{out}");
    let ours_again = dir.path().join("ours-again.safetensors");
    run_ok(&["model", "export", "--checkpoint", s(&again), "--out", s(&ours_again)]);
    assert!(std::fs::read(&ours).unwrap() == std::fs::read(&ours_again).unwrap(), "the round trip changed bytes");

    // The state dict itself imports to the same weights, its configuration read off it.
    let from_pt = dir.path().join("from-pt");
    let out = run_ok(&import_args(&fixture("scene_motion.pt"), &from_pt, None));
    assert!(out.contains("4 heads and the token counts are the paper's"), "{out}");
    let ours_pt = dir.path().join("ours-pt.safetensors");
    run_ok(&["model", "export", "--checkpoint", s(&from_pt), "--out", s(&ours_pt)]);
    assert!(std::fs::read(&ours).unwrap() == std::fs::read(&ours_pt).unwrap());

    // A folder that exists is not written over.
    let again = run(&import_args(&fixture("scene_motion.pt"), &from_pt, None));
    let stderr = String::from_utf8_lossy(&again.stderr);
    assert!(!again.status.success() && stderr.contains("exists already"), "{stderr}");
    assert!(!stderr.contains("the run stops"), "an import is not a training run: {stderr}");
}

#[test]
fn weights_that_do_not_fit_are_refused_with_the_configuration_they_fit() {
    let dir = tempfile::tempdir().unwrap();
    let tiny = workspace_root().join("configs/model-tiny.toml");
    let out = run(&import_args(&fixture("scene_motion.ckpt"), &dir.path().join("x"), Some(&tiny)));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(
        stderr.contains(
            "95 of another shape: latent_context_module.layers.0.attn.in_proj_bias is [48], the model's is [96]"
        ),
        "{stderr}"
    );
    assert!(stderr.contains("not part of the model: motion_decoder._decoders.0.tf_anchor.layers.1."), "{stderr}");
    assert!(stderr.contains("they fit this model configuration") && stderr.contains("hidden = 16"), "{stderr}");
    assert!(!dir.path().join("x").exists());

    let not_a_model = dir.path().join("other.safetensors");
    std::fs::write(&not_a_model, b"\x10\x00\x00\x00\x00\x00\x00\x00{\"a\":1}        ").unwrap();
    let out = run(&import_args(&not_a_model, &dir.path().join("y"), None));
    assert!(!out.status.success());
    let garbage = dir.path().join("garbage.pt");
    std::fs::write(&garbage, vec![0x5a; 100]).unwrap();
    let out = run(&import_args(&garbage, &dir.path().join("z"), None));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("not a PyTorch file or safetensors"), "{stderr}");
}

#[test]
fn an_imported_checkpoint_is_evaluated_submitted_rendered_benched_and_fine_tuned() {
    let Some(data) = shared_data("an_imported_checkpoint_is_evaluated_submitted_rendered_benched_and_fine_tuned")
    else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    // The fixture's sizes with the real scenes' token counts (the weights do not fix them).
    let config = dir.path().join("model.toml");
    let text = std::fs::read_to_string(fixture("model.toml")).unwrap();
    let text = text
        .replace("others = 4", "others = 48")
        .replace("lights = 3", "lights = 24")
        .replace("polylines = 6", "polylines = 128")
        .replace("views_per_scene = 3", "views_per_scene = 8");
    std::fs::write(&config, text).unwrap();
    let imported = dir.path().join("imported");
    run_ok(&import_args(&fixture("scene_motion.ckpt"), &imported, Some(&config)));

    let sample = womd_sample(&data);
    let report: serde_json::Value =
        serde_json::from_str(&run_ok(&["eval", "--checkpoint", s(&imported), "--data", s(&sample), "--json"])).unwrap();
    assert!(report["ALL"]["min_ade"].as_f64().unwrap() > 0.0, "{report}");
    let submission = dir.path().join("submission.bin");
    run_ok(&["submit", "--checkpoint", s(&imported), "--data", s(&sample), "--out", s(&submission)]);
    assert!(submission.is_file());
    let pictures = dir.path().join("pictures");
    run_ok(&[
        "render",
        "--checkpoint",
        s(&imported),
        "--data",
        s(&sample),
        "--out",
        s(&pictures),
        "--scenes",
        "1",
        "--size",
        "256",
    ]);
    assert_eq!(std::fs::read_dir(&pictures).unwrap().count(), 1);
    let bench =
        run_ok(&["bench", "latency", s(&sample), "--checkpoint", s(&imported), "--focal", "2", "--iterations", "1"]);
    assert!(bench.contains("scenario"), "{bench}");

    // Fine-tuning: the run's own config and schedule, the checkpoint's model and weights, a
    // fresh optimizer from step 0.
    let (train, _) = generated_splits(&dir.path().join("data"), 4, 2);
    let run_dir = dir.path().join("run");
    let args = |resume: &str, steps: u32| {
        vec![
            "train".to_owned(),
            "--config".into(),
            workspace_root().join("configs/smoke.toml").display().to_string(),
            "--resume".into(),
            resume.to_owned(),
            format!("run.out={:?}", run_dir.display().to_string()),
            format!("data.train=[{train:?}]"),
            "data.val=[]".into(),
            "data.batch_scenes=2".into(),
            "metrics.addr=\"\"".into(),
            format!("schedule.max_steps={steps}"),
        ]
    };
    let train_with = |args: Vec<String>| {
        let out = Command::new(scenemotion_bin()).args(&args).env("RUST_LOG", "info").output().unwrap();
        let log = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(out.status.success(), "{args:?}:\n{log}");
        (String::from_utf8_lossy(&out.stdout).into_owned(), log)
    };
    let (stdout, log) = train_with(args(s(&imported), 2));
    assert!(log.contains("model configuration taken from"), "{log}");
    assert!(log.contains("fine-tuning from") && log.contains("with a fresh optimizer, from step 0"), "{log}");
    assert!(stdout.contains("stopped at schedule.max_steps: 2 steps"), "{stdout}");
    let state = std::fs::read_to_string(run_dir.join("checkpoints/step-00000002/state.json")).unwrap();
    assert!(!state.contains("weights_from"), "{state}");
    let saved = std::fs::read_to_string(run_dir.join("checkpoints/step-00000002/config.toml")).unwrap();
    assert!(saved.contains("hidden = 16"), "{saved}");
    // The fine-tuning run's own checkpoints resume as any run's.
    let (stdout, log) = train_with(args("auto", 3));
    assert!(log.contains("resuming from") && !log.contains("fine-tuning"), "{log}");
    assert!(stdout.contains("1 steps") || stdout.contains("stopped at schedule.max_steps"), "{stdout}");
}
