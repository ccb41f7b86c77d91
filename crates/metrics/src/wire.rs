//! The accumulators' state as bytes, so that ranks that scored disjoint shares of a split can
//! send it to each other and merge (`Accumulator::to_bytes`, `merge_bytes`): little-endian
//! numbers, lengths before what they count.

/// Bytes that are not an accumulator's state of the expected kind.
#[derive(Debug, thiserror::Error)]
pub enum WireError {
    #[error("an accumulator's state ended at byte {0}, inside a value")]
    Truncated(usize),
    #[error("an accumulator's state has {0} bytes after its end")]
    Trailing(usize),
    #[error("an accumulator's state is of another kind or config: {0}")]
    Mismatch(String),
}

#[derive(Default)]
pub(crate) struct Writer(pub Vec<u8>);

impl Writer {
    pub fn u64(&mut self, v: u64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }

    pub fn f64(&mut self, v: f64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }

    pub fn f32s(&mut self, v: &[f32]) {
        self.u64(v.len() as u64);
        v.iter().for_each(|x| self.0.extend_from_slice(&x.to_le_bytes()));
    }

    pub fn bytes(&mut self, v: &[u8]) {
        self.u64(v.len() as u64);
        self.0.extend_from_slice(v);
    }
}

pub(crate) struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    pub fn new(bytes: &'a [u8]) -> Self {
        Reader { bytes, at: 0 }
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], WireError> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.bytes.len()).ok_or(WireError::Truncated(self.at))?;
        let taken = &self.bytes[self.at..end];
        self.at = end;
        Ok(taken)
    }

    pub fn u64(&mut self) -> Result<u64, WireError> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().expect("8 bytes")))
    }

    pub fn f64(&mut self) -> Result<f64, WireError> {
        Ok(f64::from_le_bytes(self.take(8)?.try_into().expect("8 bytes")))
    }

    /// A length, refused where fewer than `len * each` bytes are left.
    pub fn len(&mut self, each: usize) -> Result<usize, WireError> {
        let len = self.u64()?;
        let left = (self.bytes.len() - self.at) as u64;
        if len.checked_mul(each as u64).is_none_or(|need| need > left) {
            return Err(WireError::Truncated(self.at));
        }
        Ok(len as usize)
    }

    pub fn f32s(&mut self) -> Result<Vec<f32>, WireError> {
        let n = self.len(4)?;
        Ok(self.take(n * 4)?.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes"))).collect())
    }

    pub fn bytes(&mut self) -> Result<&'a [u8], WireError> {
        let n = self.len(1)?;
        self.take(n)
    }

    pub fn finish(self) -> Result<(), WireError> {
        match self.bytes.len() - self.at {
            0 => Ok(()),
            extra => Err(WireError::Trailing(extra)),
        }
    }
}
