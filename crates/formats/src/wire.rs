//! Protocol-buffer wire format: the few primitives the Scenario and submission schemas need.
//!
//! Decoding borrows from the input and never allocates; errors carry the byte position so a
//! caller can name where a record went wrong.

use std::fmt;

/// The wire types of the protobuf encoding.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WireType {
    Varint,
    Fixed64,
    Len,
    Fixed32,
}

impl WireType {
    fn from_bits(bits: u64) -> Option<Self> {
        match bits {
            0 => Some(WireType::Varint),
            1 => Some(WireType::Fixed64),
            2 => Some(WireType::Len),
            5 => Some(WireType::Fixed32),
            _ => None,
        }
    }

    fn bits(self) -> u64 {
        match self {
            WireType::Varint => 0,
            WireType::Fixed64 => 1,
            WireType::Len => 2,
            WireType::Fixed32 => 5,
        }
    }
}

impl fmt::Display for WireType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let name = match self {
            WireType::Varint => "varint",
            WireType::Fixed64 => "fixed64",
            WireType::Len => "length-delimited",
            WireType::Fixed32 => "fixed32",
        };
        f.write_str(name)
    }
}

/// What went wrong at the wire level.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum WireErrorKind {
    #[error("varint longer than 10 bytes")]
    MalformedVarint,
    #[error("message ends inside a field")]
    Truncated,
    #[error("unsupported wire type {0} (groups are not used by these schemas)")]
    UnsupportedWireType(u64),
    #[error("field number 0 is not allowed")]
    ZeroFieldNumber,
    #[error("expected wire type {expected}, found {found}")]
    WrongWireType { expected: WireType, found: WireType },
    #[error("string is not valid UTF-8")]
    InvalidUtf8,
}

/// A wire-level error at a byte position inside the message being decoded.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{kind} at byte {position}")]
pub struct WireError {
    pub position: usize,
    pub kind: WireErrorKind,
}

/// A cursor over one encoded message.
#[derive(Clone, Copy, Debug)]
pub struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    /// Position of `buf[0]` inside the outermost message, so nested errors report absolute offsets.
    base: usize,
}

impl<'a> Reader<'a> {
    pub fn new(buf: &'a [u8]) -> Self {
        Reader { buf, pos: 0, base: 0 }
    }

    pub fn is_empty(&self) -> bool {
        self.pos >= self.buf.len()
    }

    /// Absolute position of the cursor within the outermost message.
    pub fn position(&self) -> usize {
        self.base + self.pos
    }

    fn error(&self, kind: WireErrorKind) -> WireError {
        WireError { position: self.position(), kind }
    }

    #[inline]
    pub fn varint(&mut self) -> Result<u64, WireError> {
        let mut value = 0u64;
        for shift in 0..10 {
            let Some(&byte) = self.buf.get(self.pos) else {
                return Err(self.error(WireErrorKind::Truncated));
            };
            self.pos += 1;
            value |= u64::from(byte & 0x7f) << (7 * shift);
            if byte < 0x80 {
                return Ok(value);
            }
        }
        Err(self.error(WireErrorKind::MalformedVarint))
    }

    /// The next field key, or `None` at the end of the message.
    #[inline]
    pub fn key(&mut self) -> Result<Option<(u32, WireType)>, WireError> {
        if self.is_empty() {
            return Ok(None);
        }
        let start = *self;
        let key = self.varint()?;
        let wire_type =
            WireType::from_bits(key & 7).ok_or_else(|| start.error(WireErrorKind::UnsupportedWireType(key & 7)))?;
        let field = key >> 3;
        if field == 0 || field > u64::from(u32::MAX) {
            return Err(start.error(WireErrorKind::ZeroFieldNumber));
        }
        Ok(Some((field as u32, wire_type)))
    }

    fn take(&mut self, len: usize) -> Result<&'a [u8], WireError> {
        if self.buf.len() - self.pos < len {
            return Err(self.error(WireErrorKind::Truncated));
        }
        let bytes = &self.buf[self.pos..self.pos + len];
        self.pos += len;
        Ok(bytes)
    }

    #[inline]
    pub fn fixed64(&mut self) -> Result<u64, WireError> {
        let bytes = self.take(8)?;
        Ok(u64::from_le_bytes(bytes.try_into().expect("8 bytes")))
    }

    #[inline]
    pub fn fixed32(&mut self) -> Result<u32, WireError> {
        let bytes = self.take(4)?;
        Ok(u32::from_le_bytes(bytes.try_into().expect("4 bytes")))
    }

    /// A length-delimited payload as a reader positioned at its start.
    #[inline]
    pub fn nested(&mut self) -> Result<Reader<'a>, WireError> {
        let len = self.varint()?;
        let len = usize::try_from(len).map_err(|_| self.error(WireErrorKind::Truncated))?;
        let base = self.position();
        let buf = self.take(len)?;
        Ok(Reader { buf, pos: 0, base })
    }

    pub fn string(&mut self) -> Result<String, WireError> {
        let inner = self.nested()?;
        std::str::from_utf8(inner.buf).map(str::to_owned).map_err(|_| inner.error(WireErrorKind::InvalidUtf8))
    }

    /// Skips a field of the given wire type (unknown fields are allowed by the schema).
    pub fn skip(&mut self, wire_type: WireType) -> Result<(), WireError> {
        match wire_type {
            WireType::Varint => self.varint().map(drop),
            WireType::Fixed64 => self.take(8).map(drop),
            WireType::Fixed32 => self.take(4).map(drop),
            WireType::Len => self.nested().map(drop),
        }
    }

    /// Checks the wire type of a known field.
    #[inline]
    pub fn expect(&self, found: WireType, expected: WireType) -> Result<(), WireError> {
        if found == expected { Ok(()) } else { Err(self.error(WireErrorKind::WrongWireType { expected, found })) }
    }

    pub fn f64(&mut self, wire_type: WireType) -> Result<f64, WireError> {
        self.expect(wire_type, WireType::Fixed64)?;
        self.fixed64().map(f64::from_bits)
    }

    pub fn f32(&mut self, wire_type: WireType) -> Result<f32, WireError> {
        self.expect(wire_type, WireType::Fixed32)?;
        self.fixed32().map(f32::from_bits)
    }

    /// An int32 or int64 field (negative values arrive sign-extended to 64 bits).
    pub fn int(&mut self, wire_type: WireType) -> Result<i64, WireError> {
        self.expect(wire_type, WireType::Varint)?;
        self.varint().map(|v| v as i64)
    }

    pub fn bool(&mut self, wire_type: WireType) -> Result<bool, WireError> {
        self.expect(wire_type, WireType::Varint)?;
        self.varint().map(|v| v != 0)
    }

    /// One element of a repeated varint field, or all of them when packed.
    pub fn repeated_int(&mut self, wire_type: WireType, out: &mut Vec<i64>) -> Result<(), WireError> {
        match wire_type {
            WireType::Varint => out.push(self.varint()? as i64),
            WireType::Len => {
                let mut packed = self.nested()?;
                while !packed.is_empty() {
                    out.push(packed.varint()? as i64);
                }
            }
            found => return Err(self.error(WireErrorKind::WrongWireType { expected: WireType::Len, found })),
        }
        Ok(())
    }

    /// One element of a repeated double field, or all of them when packed.
    pub fn repeated_f64(&mut self, wire_type: WireType, out: &mut Vec<f64>) -> Result<(), WireError> {
        match wire_type {
            WireType::Fixed64 => out.push(f64::from_bits(self.fixed64()?)),
            WireType::Len => {
                let packed = self.nested()?;
                if packed.buf.len() % 8 != 0 {
                    return Err(packed.error(WireErrorKind::Truncated));
                }
                out.extend(packed.buf.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes"))));
            }
            found => return Err(self.error(WireErrorKind::WrongWireType { expected: WireType::Len, found })),
        }
        Ok(())
    }

    /// One element of a repeated float field, or all of them when packed.
    pub fn repeated_f32(&mut self, wire_type: WireType, out: &mut Vec<f32>) -> Result<(), WireError> {
        match wire_type {
            WireType::Fixed32 => out.push(f32::from_bits(self.fixed32()?)),
            WireType::Len => {
                let packed = self.nested()?;
                if packed.buf.len() % 4 != 0 {
                    return Err(packed.error(WireErrorKind::Truncated));
                }
                out.extend(packed.buf.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes"))));
            }
            found => return Err(self.error(WireErrorKind::WrongWireType { expected: WireType::Len, found })),
        }
        Ok(())
    }
}

/// Appends protobuf encodings to a byte buffer. Fields are written in the order the caller
/// gives, so an encoder that always visits fields in one order is byte-for-byte deterministic.
#[derive(Default)]
pub struct Writer {
    pub buf: Vec<u8>,
}

impl Writer {
    pub fn new() -> Self {
        Writer::default()
    }

    pub fn varint(&mut self, mut value: u64) {
        while value >= 0x80 {
            self.buf.push((value as u8) | 0x80);
            value >>= 7;
        }
        self.buf.push(value as u8);
    }

    pub fn key(&mut self, field: u32, wire_type: WireType) {
        self.varint((u64::from(field) << 3) | wire_type.bits());
    }

    pub fn int(&mut self, field: u32, value: i64) {
        self.key(field, WireType::Varint);
        self.varint(value as u64);
    }

    pub fn bool(&mut self, field: u32, value: bool) {
        self.int(field, i64::from(value));
    }

    pub fn f64(&mut self, field: u32, value: f64) {
        self.key(field, WireType::Fixed64);
        self.buf.extend_from_slice(&value.to_le_bytes());
    }

    pub fn f32(&mut self, field: u32, value: f32) {
        self.key(field, WireType::Fixed32);
        self.buf.extend_from_slice(&value.to_le_bytes());
    }

    pub fn bytes(&mut self, field: u32, value: &[u8]) {
        self.key(field, WireType::Len);
        self.varint(value.len() as u64);
        self.buf.extend_from_slice(value);
    }

    /// A nested message: encodes it into a scratch writer, then appends length and bytes.
    pub fn message(&mut self, field: u32, encode: impl FnOnce(&mut Writer)) {
        let mut inner = Writer::new();
        encode(&mut inner);
        self.bytes(field, &inner.buf);
    }

    /// A packed repeated varint field; empty fields are omitted, as protobuf does.
    pub fn packed_int(&mut self, field: u32, values: &[i64]) {
        if values.is_empty() {
            return;
        }
        let mut inner = Writer::new();
        for &v in values {
            inner.varint(v as u64);
        }
        self.bytes(field, &inner.buf);
    }

    pub fn packed_f64(&mut self, field: u32, values: &[f64]) {
        if values.is_empty() {
            return;
        }
        self.key(field, WireType::Len);
        self.varint((values.len() * 8) as u64);
        for v in values {
            self.buf.extend_from_slice(&v.to_le_bytes());
        }
    }

    pub fn packed_f32(&mut self, field: u32, values: &[f32]) {
        if values.is_empty() {
            return;
        }
        self.key(field, WireType::Len);
        self.varint((values.len() * 4) as u64);
        for v in values {
            self.buf.extend_from_slice(&v.to_le_bytes());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn varint_round_trip_including_negative_ints() {
        for value in [0i64, 1, 127, 128, 300, -1, i64::from(i32::MIN), i64::MAX] {
            let mut w = Writer::new();
            w.int(3, value);
            let mut r = Reader::new(&w.buf);
            let (field, wt) = r.key().unwrap().unwrap();
            assert_eq!(field, 3);
            assert_eq!(r.int(wt).unwrap(), value);
            assert!(r.is_empty());
        }
    }

    #[test]
    fn eleven_byte_varint_is_malformed() {
        let bytes = [0xffu8; 11];
        let err = Reader::new(&bytes).varint().unwrap_err();
        assert_eq!(err.kind, WireErrorKind::MalformedVarint);
    }

    #[test]
    fn packed_and_unpacked_repeated_agree() {
        let mut packed = Writer::new();
        packed.packed_int(9, &[5, 300, -2]);
        let mut unpacked = Writer::new();
        for v in [5, 300, -2] {
            unpacked.int(9, v);
        }
        for buf in [packed.buf, unpacked.buf] {
            let mut r = Reader::new(&buf);
            let mut out = Vec::new();
            while let Some((_, wt)) = r.key().unwrap() {
                r.repeated_int(wt, &mut out).unwrap();
            }
            assert_eq!(out, vec![5, 300, -2]);
        }
    }

    #[test]
    fn nested_length_past_end_is_truncated() {
        let bytes = [0x12u8, 0x05, 1, 2];
        let mut r = Reader::new(&bytes);
        let (_, wt) = r.key().unwrap().unwrap();
        assert_eq!(wt, WireType::Len);
        assert_eq!(r.nested().unwrap_err().kind, WireErrorKind::Truncated);
    }
}
