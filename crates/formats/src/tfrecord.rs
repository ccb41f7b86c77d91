//! TFRecord framing: `u64 length | u32 masked crc32c(length) | data | u32 masked crc32c(data)`.
//!
//! Both CRCs are verified. After a bad record the reader can go on: a bad data CRC skips just
//! that record, a bad header is resynchronised by scanning for the next valid header.

use std::fs::File;
use std::io::{BufReader, BufWriter, ErrorKind, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use crate::error::{FormatError, RecordErrorKind};

const HEADER_BYTES: u64 = 12;
const FOOTER_BYTES: u64 = 4;
const READ_BUFFER_BYTES: usize = 4 << 20;
const MASK_DELTA: u32 = 0xa282_ead8;

/// TensorFlow's masked crc32c (Castagnoli).
pub fn masked_crc32c(bytes: &[u8]) -> u32 {
    let crc = crc32c::crc32c(bytes);
    crc.rotate_right(15).wrapping_add(MASK_DELTA)
}

/// Where one record lies in its file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RecordSpan {
    /// Byte offset of the record's length header.
    pub offset: u64,
    /// Length of the record's data.
    pub length: u64,
}

impl RecordSpan {
    /// Bytes the whole framed record occupies.
    pub fn framed_len(&self) -> u64 {
        HEADER_BYTES + self.length + FOOTER_BYTES
    }
}

/// A record read from a file, borrowing the reader's buffer.
pub struct Record<'a> {
    /// Number of the record in its file, counting from 0 (corrupt ones included).
    pub index: u64,
    pub offset: u64,
    pub data: &'a [u8],
}

/// Streams the records of one TFRecord file with large buffered reads.
pub struct RecordReader<R: Read> {
    inner: R,
    path: PathBuf,
    file_len: u64,
    offset: u64,
    index: u64,
    buf: Vec<u8>,
    needs_resync: bool,
    /// A header found by `resync`, already consumed from `inner`.
    pending_header: Option<[u8; 12]>,
    finished: bool,
}

impl RecordReader<BufReader<File>> {
    /// Opens a file; an empty file is an error, since no shard is ever legitimately empty.
    pub fn open(path: &Path) -> Result<Self, FormatError> {
        let (file, file_len) = open_shard(path)?;
        Ok(Self::new(BufReader::with_capacity(READ_BUFFER_BYTES, file), path, file_len))
    }
}

impl<R: Read> RecordReader<R> {
    /// `path` names the source in errors; `file_len` is the total number of bytes `inner` holds.
    pub fn new(inner: R, path: &Path, file_len: u64) -> Self {
        RecordReader {
            inner,
            path: path.to_owned(),
            file_len,
            offset: 0,
            index: 0,
            buf: Vec::new(),
            needs_resync: false,
            pending_header: None,
            finished: false,
        }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn record_error(&mut self, offset: u64, kind: RecordErrorKind) -> FormatError {
        let err = FormatError::Record { path: self.path.clone(), record: self.index, offset, kind };
        self.index += 1;
        err
    }

    fn read_exact(&mut self, out_len: usize) -> Result<(), FormatError> {
        self.buf.resize(out_len, 0);
        self.inner.read_exact(&mut self.buf).map_err(|e| FormatError::io(&self.path, e))?;
        self.offset += out_len as u64;
        Ok(())
    }

    /// The next record. After an error, calling again skips the damage and goes on.
    #[allow(clippy::should_implement_trait)] // a lending iterator: the record borrows the buffer
    pub fn next(&mut self) -> Option<Result<Record<'_>, FormatError>> {
        if self.finished {
            return None;
        }
        if self.needs_resync {
            self.needs_resync = false;
            match self.resync() {
                Ok(true) => {}
                Ok(false) => {
                    self.finished = true;
                    return None;
                }
                Err(e) => {
                    self.finished = true;
                    return Some(Err(e));
                }
            }
        }
        let start = self.offset;
        let available = self.file_len - start;
        if available == 0 {
            self.finished = true;
            return None;
        }
        if available < HEADER_BYTES {
            self.finished = true;
            return Some(Err(self.record_error(start, RecordErrorKind::TruncatedHeader { available })));
        }
        let header: [u8; 12] = match self.pending_header.take() {
            Some(header) => {
                self.offset += HEADER_BYTES;
                header
            }
            None => {
                if let Err(e) = self.read_exact(HEADER_BYTES as usize) {
                    self.finished = true;
                    return Some(Err(e));
                }
                self.buf[..12].try_into().expect("12 bytes")
            }
        };
        let length = u64::from_le_bytes(header[..8].try_into().expect("8 bytes"));
        let stored = u32::from_le_bytes(header[8..].try_into().expect("4 bytes"));
        let computed = masked_crc32c(&header[..8]);
        if stored != computed {
            self.buf.clear();
            self.buf.extend_from_slice(&header);
            self.needs_resync = true;
            return Some(Err(self.record_error(start, RecordErrorKind::LengthCrc { stored, computed })));
        }
        let available = self.file_len - self.offset;
        if length.saturating_add(FOOTER_BYTES) > available {
            self.finished = true;
            return Some(Err(self.record_error(start, RecordErrorKind::LengthPastEnd { length, available })));
        }
        if let Err(e) = self.read_exact(length as usize + FOOTER_BYTES as usize) {
            self.finished = true;
            return Some(Err(e));
        }
        let data_len = length as usize;
        let stored = u32::from_le_bytes(self.buf[data_len..].try_into().expect("4 bytes"));
        let computed = masked_crc32c(&self.buf[..data_len]);
        if stored != computed {
            return Some(Err(self.record_error(start, RecordErrorKind::DataCrc { stored, computed })));
        }
        let index = self.index;
        self.index += 1;
        Some(Ok(Record { index, offset: start, data: &self.buf[..data_len] }))
    }

    /// Slides a 12-byte window forward from just after the bad header until it holds a header
    /// with a valid CRC whose record fits in the file. Returns false at the end of the file.
    fn resync(&mut self) -> Result<bool, FormatError> {
        // The bad header's 12 bytes were consumed; restart the search one byte after its start.
        let mut window: Vec<u8> = self.buf[1..12].to_vec();
        let mut window_start = self.offset - 11;
        let mut byte = [0u8; 1];
        loop {
            if window.len() == 12 {
                let length = u64::from_le_bytes(window[..8].try_into().expect("8 bytes"));
                let stored = u32::from_le_bytes(window[8..].try_into().expect("4 bytes"));
                let fits = length.saturating_add(HEADER_BYTES + FOOTER_BYTES) <= self.file_len - window_start;
                if fits && masked_crc32c(&window[..8]) == stored {
                    // Hand the found header back to `next` by replaying it from the buffer.
                    self.offset = window_start;
                    self.pending_header = Some(window.try_into().expect("12 bytes"));
                    return Ok(true);
                }
                window.remove(0);
                window_start += 1;
            }
            match self.inner.read(&mut byte) {
                Ok(0) => {
                    self.offset = self.file_len;
                    return Ok(false);
                }
                Ok(_) => window.push(byte[0]),
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(e) => return Err(FormatError::io(&self.path, e)),
            }
        }
    }
}

/// Opens a shard and gives its length, which the reader checks every record against: a pipe, a
/// device or a folder has none, and neither has a `/proc` file (0 bytes that still read).
fn open_shard(path: &Path) -> Result<(File, u64), FormatError> {
    use std::os::unix::fs::FileTypeExt;
    let mut file = File::open(path).map_err(|e| FormatError::io(path, e))?;
    let meta = file.metadata().map_err(|e| FormatError::io(path, e))?;
    let kind = meta.file_type();
    let not_regular = |what| Err(FormatError::NotRegular { path: path.to_owned(), what });
    if kind.is_dir() {
        return not_regular("a folder");
    }
    if kind.is_fifo() || kind.is_socket() {
        return not_regular("a pipe");
    }
    if kind.is_char_device() || kind.is_block_device() {
        return not_regular("a device");
    }
    if meta.len() == 0 {
        let mut first = [0u8; 1];
        if file.read(&mut first).is_ok_and(|n| n > 0) {
            return not_regular("a file whose length reads 0 though it holds bytes (a /proc file?)");
        }
        return Err(FormatError::EmptyFile { path: path.to_owned() });
    }
    Ok((file, meta.len()))
}

/// Scans a file's record boundaries by reading headers and seeking past the data, which is
/// neither read nor checked. Header CRCs and lengths are checked.
pub fn scan_records(path: &Path) -> Result<Vec<RecordSpan>, FormatError> {
    let (file, file_len) = open_shard(path)?;
    let mut reader = BufReader::with_capacity(64 << 10, file);
    let mut spans = Vec::new();
    let mut offset = 0u64;
    while offset < file_len {
        let record_error =
            |kind| FormatError::Record { path: path.to_owned(), record: spans.len() as u64, offset, kind };
        let available = file_len - offset;
        if available < HEADER_BYTES {
            return Err(record_error(RecordErrorKind::TruncatedHeader { available }));
        }
        let mut header = [0u8; 12];
        reader.read_exact(&mut header).map_err(|e| FormatError::io(path, e))?;
        let length = u64::from_le_bytes(header[..8].try_into().expect("8 bytes"));
        let stored = u32::from_le_bytes(header[8..].try_into().expect("4 bytes"));
        let computed = masked_crc32c(&header[..8]);
        if stored != computed {
            return Err(record_error(RecordErrorKind::LengthCrc { stored, computed }));
        }
        let available = available - HEADER_BYTES;
        if length.saturating_add(FOOTER_BYTES) > available {
            return Err(record_error(RecordErrorKind::LengthPastEnd { length, available }));
        }
        let span = RecordSpan { offset, length };
        reader.seek_relative((length + FOOTER_BYTES) as i64).map_err(|e| FormatError::io(path, e))?;
        offset += span.framed_len();
        spans.push(span);
    }
    Ok(spans)
}

/// Reads and verifies the one record at `span` (as found by a scan or the dataset index).
pub fn read_record_at(file: &mut File, path: &Path, record: u64, span: RecordSpan) -> Result<Vec<u8>, FormatError> {
    let record_error = |kind| FormatError::Record { path: path.to_owned(), record, offset: span.offset, kind };
    file.seek(SeekFrom::Start(span.offset)).map_err(|e| FormatError::io(path, e))?;
    let mut framed = vec![0u8; span.framed_len() as usize];
    file.read_exact(&mut framed).map_err(|e| match e.kind() {
        ErrorKind::UnexpectedEof => record_error(RecordErrorKind::LengthPastEnd { length: span.length, available: 0 }),
        _ => FormatError::io(path, e),
    })?;
    let length = u64::from_le_bytes(framed[..8].try_into().expect("8 bytes"));
    let stored = u32::from_le_bytes(framed[8..12].try_into().expect("4 bytes"));
    let computed = masked_crc32c(&framed[..8]);
    if stored != computed || length != span.length {
        return Err(record_error(RecordErrorKind::LengthCrc { stored, computed }));
    }
    let data_end = 12 + span.length as usize;
    let stored = u32::from_le_bytes(framed[data_end..].try_into().expect("4 bytes"));
    let computed = masked_crc32c(&framed[12..data_end]);
    if stored != computed {
        return Err(record_error(RecordErrorKind::DataCrc { stored, computed }));
    }
    framed.truncate(data_end);
    framed.drain(..12);
    Ok(framed)
}

/// Writes TFRecord framing around each record.
pub struct RecordWriter<W: Write> {
    inner: W,
    path: PathBuf,
}

impl RecordWriter<BufWriter<File>> {
    pub fn create(path: &Path) -> Result<Self, FormatError> {
        let file = File::create(path).map_err(|e| FormatError::io(path, e))?;
        Ok(Self::new(BufWriter::with_capacity(1 << 20, file), path))
    }
}

impl<W: Write> RecordWriter<W> {
    pub fn new(inner: W, path: &Path) -> Self {
        RecordWriter { inner, path: path.to_owned() }
    }

    pub fn write(&mut self, data: &[u8]) -> Result<(), FormatError> {
        let length = (data.len() as u64).to_le_bytes();
        let io = |e| FormatError::io(&self.path, e);
        self.inner.write_all(&length).map_err(io)?;
        self.inner.write_all(&masked_crc32c(&length).to_le_bytes()).map_err(io)?;
        self.inner.write_all(data).map_err(io)?;
        self.inner.write_all(&masked_crc32c(data).to_le_bytes()).map_err(io)?;
        Ok(())
    }

    /// Hands what is buffered on to the inner writer's destination.
    pub fn flush(&mut self) -> Result<(), FormatError> {
        self.inner.flush().map_err(|e| FormatError::io(&self.path, e))
    }

    pub fn get_ref(&self) -> &W {
        &self.inner
    }

    /// Flushes and returns the inner writer.
    pub fn finish(mut self) -> Result<W, FormatError> {
        self.inner.flush().map_err(|e| FormatError::io(&self.path, e))?;
        Ok(self.inner)
    }
}
