//! The deploy/ files: the dashboard is valid JSON, every scenemotion metric that a panel or
//! a rule names is one the code exports, and promtool accepts the Prometheus files.

use std::collections::BTreeSet;
use std::process::Command;

use scenemotion_e2e::{program, workspace_root};

/// Every series name the trainers and workers export (histograms with their suffixes).
fn exported() -> BTreeSet<String> {
    let registry = scenemotion_telemetry::registry(&[("job", "j".into()), ("rank", "0".into())]).unwrap();
    scenemotion_telemetry::trainer::TrainerMetrics::register(&registry, "cpu", "0").unwrap();
    scenemotion_telemetry::worker::WorkerMetrics::register(&registry).unwrap();
    let mut names = BTreeSet::new();
    for family in registry.gather() {
        let name = family.name().to_string();
        if family.get_field_type() == prometheus::proto::MetricType::HISTOGRAM {
            for suffix in ["_bucket", "_sum", "_count"] {
                names.insert(format!("{name}{suffix}"));
            }
        }
        names.insert(name);
    }
    names
}

/// The `scenemotion_...` identifiers in `text` (recording rules are `scenemotion:...`).
fn referenced(text: &str) -> BTreeSet<String> {
    let mut found = BTreeSet::new();
    let mut rest = text;
    while let Some(i) = rest.find("scenemotion_") {
        let before = rest[..i].chars().last();
        let tail = &rest[i..];
        let end = tail.find(|c: char| !(c.is_ascii_alphanumeric() || c == '_')).unwrap_or(tail.len());
        if !before.is_some_and(|c| c.is_ascii_alphanumeric() || c == '_' || c == ':') {
            found.insert(tail[..end].to_string());
        }
        rest = &tail[end..];
    }
    found
}

#[test]
fn every_metric_the_dashboard_and_rules_name_is_exported() {
    let deploy = workspace_root().join("deploy");
    let dashboard: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(deploy.join("grafana/dashboards/scenemotion.json")).unwrap())
            .expect("the dashboard is valid JSON");
    let panels = dashboard["panels"].as_array().expect("panels");
    assert!(panels.len() >= 10);
    let mut exprs = String::new();
    for panel in panels {
        let targets = panel["targets"].as_array().unwrap_or_else(|| panic!("panel {} has no targets", panel["title"]));
        for t in targets {
            exprs.push_str(t["expr"].as_str().expect("an expression"));
            exprs.push('\n');
        }
    }
    let rules = std::fs::read_to_string(deploy.join("prometheus/rules.yml")).unwrap();
    let exported = exported();
    let named: BTreeSet<String> = referenced(&exprs).union(&referenced(&rules)).cloned().collect();
    assert!(named.len() >= 15, "{named:?}");
    let missing: Vec<&String> = named.iter().filter(|n| !exported.contains(*n)).collect();
    assert!(missing.is_empty(), "named in deploy/ but not exported: {missing:?}\nexported: {exported:?}");
    // The dashboard's panels cover what a run is watched by.
    for needed in [
        "scenemotion_train_loss",
        "scenemotion_train_learning_rate",
        "scenemotion_train_data_wait_ratio",
        "scenemotion_worker_scenes_built_total",
        "scenemotion_process_resident_memory_bytes",
        "DCGM_FI_DEV_GPU_UTIL",
    ] {
        assert!(exprs.contains(needed), "no panel shows {needed}");
    }
}

/// `promtool check` accepts the config and the rules, and `promtool test rules` runs the alerts'
/// unit tests (`rules.test.yml`: each alert fires on the series that should raise it and stays
/// silent on a healthy rank).
#[test]
fn promtool_accepts_the_prometheus_config_and_rules() {
    if program("promtool_accepts_the_prometheus_config_and_rules", "promtool", "prometheus").is_none() {
        return;
    }
    let dir = workspace_root().join("deploy/prometheus");
    for args in
        [["check", "rules", "rules.yml"], ["check", "config", "prometheus.yml"], ["test", "rules", "rules.test.yml"]]
    {
        let out = Command::new("promtool").args(args).current_dir(&dir).output().unwrap();
        assert!(
            out.status.success(),
            "promtool {args:?}:\n{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }
}

/// The image every deployment file runs is the one the container definition builds and the
/// docs document: ghcr.io/scenemotion/scenemotion tagged with the workspace version.
#[test]
fn the_deployment_files_run_the_one_image_the_container_definition_builds() {
    let root = workspace_root();
    let manifest = std::fs::read_to_string(root.join("Cargo.toml")).unwrap();
    let package = &manifest[manifest.find("[workspace.package]").expect("a [workspace.package] table")..];
    let version = package
        .lines()
        .find_map(|line| line.strip_prefix("version = \""))
        .and_then(|rest| rest.strip_suffix('"'))
        .expect("a workspace version");
    let image = format!("ghcr.io/scenemotion/scenemotion:{version}");
    for file in
        ["deploy/container/Dockerfile", "deploy/k8s/scenemotion.yaml", "deploy/compose.yaml", "docs/distributed.md"]
    {
        let text = std::fs::read_to_string(root.join(file)).unwrap();
        let uses: Vec<&str> = text
            .match_indices("ghcr.io/scenemotion/scenemotion")
            .map(|(at, _)| text[at..].split(|c: char| c.is_whitespace() || c == '`').next().unwrap())
            .collect();
        assert!(!uses.is_empty(), "{file} does not name the image {image}");
        assert!(uses.iter().all(|u| *u == image), "{file} names {uses:?}, not only {image}");
    }
    // The build stage is the script CI runs, and the runtime stage installs the listed packages.
    let dockerfile = std::fs::read_to_string(root.join("deploy/container/Dockerfile")).unwrap();
    assert!(dockerfile.contains("RUN deploy/container/build.sh /stage"));
    assert!(dockerfile.contains("runtime-packages.txt"));
    assert!(dockerfile.contains("NVIDIA_DRIVER_CAPABILITIES=compute,utility,graphics"));
}
