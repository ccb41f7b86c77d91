//! The scene the model's tests run on, and its one-scene batch.

use scenemotion_formats::Scenario;
use scenemotion_samples::{AlignedBytes, Dims, Layout, MemoryScenes, Ranking, collate};

/// The real WOMD scenario if the sample data is there, a generated one otherwise.
pub fn real_scenario() -> Scenario {
    let dir = std::env::var_os("SCENEMOTION_SHARED_DATA")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data"));
    let path = dir.join("womd/motion_data_one_scenario.tfrecord");
    match scenemotion_formats::ScenarioReader::open(&path) {
        Ok(mut reader) => reader.next().expect("one record").expect("decodes").1,
        Err(_) => {
            eprintln!("sample data not found at {}: using a generated scene", path.display());
            scenemotion_synth::generate(1, 0)
        }
    }
}

/// A batch of `scenario` alone, with WOMD's dimensions, as evaluation builds it.
pub fn batch_bytes(scenario: &Scenario) -> AlignedBytes {
    let dims = Dims::WOMD;
    let mut bytes = AlignedBytes::zeroed(Layout::new(dims, 1).total_bytes);
    let mut source = MemoryScenes { scenarios: std::slice::from_ref(scenario), dims, ranking: Ranking::Evaluation };
    collate(bytes.as_mut_slice(), dims, &mut source, &[(0, 0)], None, 0, 0).unwrap();
    bytes
}
