//! The blocks the GPU attention kernels work in: a file of its own because the kernels
//! (`gpu.rs`) and the operation (`mod.rs`) both read them.

/// The blocks of the GPU kernels (FlashAttention-2's structure): a workgroup of `rows` threads
/// takes that many queries (forward, dQ) or keys (dK, dV), one each, and stages `cols` keys (or
/// queries) at a time in shared memory. Written `ROWSxCOLS`, as `64x32`. A device with fewer
/// threads per workgroup or less shared memory runs the largest blocks it can within these.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct GpuTiles {
    pub rows: u32,
    pub cols: u32,
}

impl GpuTiles {
    /// 64 threads a workgroup; tiles of 32 rows of 64 + 64 values, 16.6 KB of shared memory.
    pub const DEFAULT: GpuTiles = GpuTiles { rows: 64, cols: 32 };
    /// The most threads a workgroup that any of wgpu's APIs allows.
    const MOST: u32 = 1024;
}

impl Default for GpuTiles {
    fn default() -> Self {
        GpuTiles::DEFAULT
    }
}

impl std::fmt::Display for GpuTiles {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}x{}", self.rows, self.cols)
    }
}

#[derive(Debug, thiserror::Error)]
#[error("attention tiles `{given}`: expected ROWSxCOLS, each from 1 to 1024 (as 64x32)")]
pub struct GpuTilesError {
    given: String,
}

impl std::str::FromStr for GpuTiles {
    type Err = GpuTilesError;

    fn from_str(given: &str) -> Result<Self, Self::Err> {
        let error = || GpuTilesError { given: given.to_owned() };
        let (rows, cols) = given.split_once('x').ok_or_else(error)?;
        let size = |s: &str| s.trim().parse::<u32>().ok().filter(|n| (1..=GpuTiles::MOST).contains(n));
        Ok(GpuTiles { rows: size(rows).ok_or_else(error)?, cols: size(cols).ok_or_else(error)? })
    }
}

impl TryFrom<String> for GpuTiles {
    type Error = GpuTilesError;

    fn try_from(given: String) -> Result<Self, Self::Error> {
        given.parse()
    }
}

impl From<GpuTiles> for String {
    fn from(tiles: GpuTiles) -> String {
        tiles.to_string()
    }
}
