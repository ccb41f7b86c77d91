//! The scene the model's tests run on, and its one-scene batch.

use scenemotion_formats::Scenario;
use scenemotion_samples::{AlignedBytes, Dims, Layout, MemoryScenes, Ranking, collate};

/// The real WOMD scenario of the sample data, or `None` after recording that `test` skipped.
pub fn real_scenario(test: &str) -> Option<Scenario> {
    let data = scenemotion_testkit::shared_data(test)?;
    let path = scenemotion_testkit::womd_sample(&data);
    let mut reader = scenemotion_formats::ScenarioReader::open(&path).expect("the WOMD sample opens");
    Some(reader.next().expect("one record").expect("decodes").1)
}

/// A batch of `scenario` alone, with WOMD's dimensions, as evaluation builds it.
pub fn batch_bytes(scenario: &Scenario) -> AlignedBytes {
    let dims = Dims::WOMD;
    let mut bytes = AlignedBytes::zeroed(Layout::new(dims, 1).total_bytes);
    let mut source = MemoryScenes { scenarios: std::slice::from_ref(scenario), dims, ranking: Ranking::Evaluation };
    collate(bytes.as_mut_slice(), dims, &mut source, &[(0, 0)], None, 0, 0).unwrap();
    bytes
}
