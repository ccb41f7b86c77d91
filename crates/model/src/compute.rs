//! How a model computes, as a value the model carries and its forward pass hands down to every
//! layer and backend operation (and that the operations' backward passes keep): the precision,
//! the GPU attention kernels' tiles, and a count of the CPU kernels' matrix products when a
//! bench asks for one. Two models in one process may compute differently.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use crate::ops::attention::GpuTiles;
use crate::precision::Precision;

#[derive(Clone, Debug, Default)]
pub struct Compute {
    pub precision: Precision,
    pub attention_tiles: GpuTiles,
    /// Where the CPU kernels add their matrix products' operations; None: not counted.
    pub product_count: Option<ProductCount>,
}

impl Compute {
    /// In `precision`, with `attention_tiles` (read on a GPU only), products not counted.
    pub fn new(precision: Precision, attention_tiles: GpuTiles) -> Self {
        Compute { precision, attention_tiles, product_count: None }
    }

    /// The same, with the CPU kernels' products counted into `count`.
    pub fn counting_into(self, count: ProductCount) -> Self {
        Compute { product_count: Some(count), ..self }
    }
}

/// The floating-point operations (2mnk each) of the matrix products that the CPU kernels ran
/// with a [`Compute`] holding this count, on any thread; clones share one count.
#[derive(Clone, Debug, Default)]
pub struct ProductCount(Arc<AtomicU64>);

impl ProductCount {
    pub fn flops(&self) -> u64 {
        self.0.load(Ordering::Relaxed)
    }

    pub(crate) fn add_product(&self, [m, n, k]: [usize; 3]) {
        self.0.fetch_add(2 * (m * n * k) as u64, Ordering::Relaxed);
    }
}
