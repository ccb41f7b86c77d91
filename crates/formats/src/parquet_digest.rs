//! A SHA-256 of a parquet file's pages, carried in its footer, for the parquet files we write
//! (generated AV2 scenes, AV2 submissions). Parquet has no checksum that its Rust writer fills
//! in, and a flipped byte inside a compressed page can decode to other values without an error
//! (docs/data.md); with the digest, a reader of our own files refuses such a file. Files
//! written by others carry no digest and are read as they are.
//!
//! The digest covers the file's first `bytes` bytes: the magic and every row group's pages,
//! written before the digest is taken; the footer after them is checked by its own decoding.

use std::fs::File;
use std::io::{Read, Write};
use std::path::Path;

use parquet::arrow::ArrowWriter;
use parquet::file::metadata::{KeyValue, ParquetMetaData};
use sha2::{Digest, Sha256};

use crate::FormatError;

/// The footer keys: the digest in hex, and how many bytes from the start it covers.
pub const SHA256_KEY: &str = "scenemotion.pages.sha256";
pub const BYTES_KEY: &str = "scenemotion.pages.bytes";

/// A writer that hashes what passes through it.
pub struct Hashing<W> {
    inner: W,
    hasher: Sha256,
    bytes: u64,
}

impl<W: Write> Hashing<W> {
    pub fn new(inner: W) -> Self {
        Hashing { inner, hasher: Sha256::new(), bytes: 0 }
    }

    pub fn into_inner(self) -> W {
        self.inner
    }
}

impl<W: Write> Write for Hashing<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.hasher.update(&buf[..n]);
        self.bytes += n as u64;
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

/// Writes the last row group, records the digest of everything written so far in the footer,
/// and closes the file; returns the inner writer.
pub fn close_with_digest<W: Write + Send>(mut writer: ArrowWriter<Hashing<W>>) -> parquet::errors::Result<W> {
    writer.flush()?;
    writer.sync()?;
    let hashing = writer.inner();
    let digest = to_hex(&hashing.hasher.clone().finalize());
    let bytes = hashing.bytes;
    writer.append_key_value_metadata(KeyValue::new(SHA256_KEY.into(), digest));
    writer.append_key_value_metadata(KeyValue::new(BYTES_KEY.into(), bytes.to_string()));
    Ok(writer.into_inner()?.into_inner())
}

/// Checks the pages of `path` against the digest in its footer, where it has one.
pub fn verify(path: &Path, metadata: &ParquetMetaData) -> Result<(), FormatError> {
    let damaged = |message: String| FormatError::Damaged { path: path.to_owned(), message };
    let Some(pairs) = metadata.file_metadata().key_value_metadata() else { return Ok(()) };
    let value = |key: &str| pairs.iter().find(|kv| kv.key == key).and_then(|kv| kv.value.as_deref());
    let Some(expected) = value(SHA256_KEY) else { return Ok(()) };
    let bytes: u64 = value(BYTES_KEY)
        .and_then(|b| b.parse().ok())
        .ok_or_else(|| damaged(format!("its footer has a page digest but no readable `{BYTES_KEY}`")))?;
    let mut covered = File::open(path).map_err(|e| FormatError::io(path, e))?.take(bytes);
    let (mut hasher, mut read, mut buffer) = (Sha256::new(), 0u64, vec![0u8; 1 << 16]);
    loop {
        let n = match covered.read(&mut buffer) {
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            read => read.map_err(|e| FormatError::io(path, e))?,
        };
        if n == 0 {
            break;
        }
        hasher.update(&buffer[..n]);
        read += n as u64;
    }
    if read != bytes {
        return Err(damaged(format!("its page digest covers {bytes} bytes and the file holds {read}")));
    }
    let found = to_hex(&hasher.finalize());
    if found != expected {
        return Err(damaged(format!(
            "its pages do not match the SHA-256 its writer recorded (recorded {expected}, found {found}): the file is damaged"
        )));
    }
    Ok(())
}

fn to_hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use arrow_array::{Float64Array, RecordBatch};
    use arrow_schema::{DataType, Field, Schema};
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

    use super::*;

    fn write(path: &Path, digest: bool) {
        let schema = Arc::new(Schema::new(vec![Field::new("x", DataType::Float64, false)]));
        let values = Arc::new(Float64Array::from((0..2000).map(f64::from).collect::<Vec<_>>()));
        let batch = RecordBatch::try_new(schema.clone(), vec![values]).unwrap();
        let file = File::create(path).unwrap();
        if digest {
            let mut writer = ArrowWriter::try_new(Hashing::new(file), schema, None).unwrap();
            writer.write(&batch).unwrap();
            close_with_digest(writer).unwrap();
        } else {
            let mut writer = ArrowWriter::try_new(file, schema, None).unwrap();
            writer.write(&batch).unwrap();
            writer.close().unwrap();
        }
    }

    fn check(path: &Path) -> Result<(), FormatError> {
        let builder = ParquetRecordBatchReaderBuilder::try_new(File::open(path).unwrap()).unwrap();
        verify(path, builder.metadata())
    }

    #[test]
    fn a_flipped_page_byte_is_caught_and_a_file_without_a_digest_is_read() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.parquet");
        write(&path, true);
        check(&path).unwrap();
        let mut bytes = std::fs::read(&path).unwrap();
        // A byte inside the first page's values (the footer is at the end).
        bytes[100] ^= 0x10;
        std::fs::write(&path, &bytes).unwrap();
        let error = check(&path).unwrap_err().to_string();
        assert!(error.contains("do not match the SHA-256"), "{error}");
        assert!(error.contains("a.parquet"), "{error}");

        let plain = dir.path().join("b.parquet");
        write(&plain, false);
        check(&plain).unwrap();
    }
}
