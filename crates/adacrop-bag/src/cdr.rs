//! CDR (XCDR1), the byte encoding of ROS 2 messages in bags: a reader and a writer.
//!
//! A serialised message starts with a 4-byte encapsulation header: `00 00` (big endian) or
//! `00 01` (little endian), then two option bytes that carry nothing we need. Every primitive
//! of size `n` (1, 2, 4 or 8 bytes) is aligned to a multiple of `n` counted from the first byte
//! *after* the header. Strings are a `u32` length that counts a terminating NUL, the bytes and
//! the NUL; sequences are a `u32` element count and the elements; fixed arrays are the elements
//! alone. Parameter-list and XCDR2 encapsulations are refused.
//!
//! The same reader and writer also do ROS 1's serialisation ([`CdrReader::ros1`],
//! [`CdrWriter::ros1`]): little endian, no encapsulation header, no alignment, and strings
//! without the terminating NUL (the length counts the bytes alone).

use thiserror::Error;

/// Why a CDR buffer could not be decoded.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum CdrError {
    /// The buffer is shorter than the 4-byte encapsulation header.
    #[error("message is {len} bytes, shorter than the 4-byte CDR header")]
    NoHeader {
        /// Buffer length.
        len: usize,
    },
    /// The encapsulation is not plain XCDR1.
    #[error(
        "unsupported CDR encapsulation {0:02x} {1:02x} (only plain CDR, 00 00 or 00 01, is read)"
    )]
    Encapsulation(u8, u8),
    /// The message ended before a field did.
    #[error("message ends early: {need} bytes needed at offset {at}, {len} in the message")]
    Truncated {
        /// Bytes the field needed.
        need: usize,
        /// Offset of the field (after the header).
        at: usize,
        /// Body length (after the header).
        len: usize,
    },
    /// A string is not NUL-terminated UTF-8.
    #[error("string at offset {at} is not NUL-terminated UTF-8")]
    BadString {
        /// Offset of the string's length field.
        at: usize,
    },
    /// A boolean byte other than 0 or 1.
    #[error("boolean at offset {at} holds {value}")]
    BadBool {
        /// Offset.
        at: usize,
        /// The byte.
        value: u8,
    },
}

/// Reads CDR fields in order from a serialised message.
#[derive(Debug, Clone)]
pub struct CdrReader<'a> {
    body: &'a [u8],
    pos: usize,
    little: bool,
    ros1: bool,
}

impl<'a> CdrReader<'a> {
    /// A reader positioned after the encapsulation header.
    pub fn new(data: &'a [u8]) -> Result<Self, CdrError> {
        let header = data
            .get(..4)
            .ok_or(CdrError::NoHeader { len: data.len() })?;
        let little = match (header[0], header[1]) {
            (0, 0) => false,
            (0, 1) => true,
            (a, b) => return Err(CdrError::Encapsulation(a, b)),
        };
        Ok(Self {
            body: &data[4..],
            pos: 0,
            little,
            ros1: false,
        })
    }

    /// A reader of a ROS 1 serialised message (little endian, unaligned, no header).
    pub fn ros1(data: &'a [u8]) -> Self {
        Self {
            body: data,
            pos: 0,
            little: true,
            ros1: true,
        }
    }

    /// Whether the message is ROS 1 serialised rather than CDR.
    pub fn is_ros1(&self) -> bool {
        self.ros1
    }

    /// Whether the message is little endian.
    pub fn is_little_endian(&self) -> bool {
        self.little
    }

    /// Offset after the header of the next byte to read.
    pub fn position(&self) -> usize {
        self.pos
    }

    fn take(&mut self, n: usize, align: usize) -> Result<&'a [u8], CdrError> {
        let align = if self.ros1 { 1 } else { align };
        let start = self.pos.next_multiple_of(align);
        let end = start.checked_add(n).filter(|&e| e <= self.body.len());
        let Some(end) = end else {
            return Err(CdrError::Truncated {
                need: n,
                at: start,
                len: self.body.len(),
            });
        };
        self.pos = end;
        Ok(&self.body[start..end])
    }

    /// The next `N`-byte primitive (aligned to `N`), its bytes in little-endian order.
    fn array<const N: usize>(&mut self) -> Result<[u8; N], CdrError> {
        let bytes = self.take(N, N)?;
        let mut out = [0u8; N];
        out.copy_from_slice(bytes);
        if !self.little {
            out.reverse();
        }
        Ok(out)
    }

    /// A `uint8`.
    pub fn u8(&mut self) -> Result<u8, CdrError> {
        Ok(self.take(1, 1)?[0])
    }

    /// A `bool` (one byte, 0 or 1).
    pub fn bool(&mut self) -> Result<bool, CdrError> {
        let at = self.pos;
        match self.u8()? {
            0 => Ok(false),
            1 => Ok(true),
            value => Err(CdrError::BadBool { at, value }),
        }
    }

    /// A `uint32`.
    pub fn u32(&mut self) -> Result<u32, CdrError> {
        Ok(u32::from_le_bytes(self.array::<4>()?))
    }

    /// An `int32`.
    pub fn i32(&mut self) -> Result<i32, CdrError> {
        Ok(i32::from_le_bytes(self.array::<4>()?))
    }

    /// A `float64`.
    pub fn f64(&mut self) -> Result<f64, CdrError> {
        Ok(f64::from_le_bytes(self.array::<8>()?))
    }

    /// A fixed-size `float64[N]`.
    pub fn f64_array<const N: usize>(&mut self) -> Result<[f64; N], CdrError> {
        let mut out = [0.0; N];
        for v in &mut out {
            *v = self.f64()?;
        }
        Ok(out)
    }

    /// A `float64[]` sequence.
    pub fn f64_seq(&mut self) -> Result<Vec<f64>, CdrError> {
        let n = self.u32()? as usize;
        // Refuse a count the rest of the message cannot hold before allocating for it.
        if n.saturating_mul(8) > self.body.len().saturating_sub(self.pos) {
            return Err(CdrError::Truncated {
                need: n.saturating_mul(8),
                at: self.pos,
                len: self.body.len(),
            });
        }
        (0..n).map(|_| self.f64()).collect()
    }

    /// A `uint8[]` sequence, borrowed from the message.
    pub fn bytes(&mut self) -> Result<&'a [u8], CdrError> {
        let n = self.u32()? as usize;
        self.take(n, 1)
    }

    /// A `string`.
    pub fn string(&mut self) -> Result<String, CdrError> {
        let at = self.pos;
        let n = self.u32()? as usize;
        let bytes = self.take(n, 1)?;
        if self.ros1 {
            return std::str::from_utf8(bytes)
                .map(str::to_string)
                .map_err(|_| CdrError::BadString { at });
        }
        // The length counts the terminating NUL; a zero length (no NUL) is read as "".
        let text = match bytes.split_last() {
            None => &[][..],
            Some((0, text)) => text,
            Some(_) => return Err(CdrError::BadString { at }),
        };
        std::str::from_utf8(text)
            .map(str::to_string)
            .map_err(|_| CdrError::BadString { at })
    }
}

/// Writes CDR fields in order (for tests and for writing bags).
#[derive(Debug, Clone)]
pub struct CdrWriter {
    buf: Vec<u8>,
    little: bool,
    ros1: bool,
}

impl CdrWriter {
    /// A writer of the given byte order; the encapsulation header is written first.
    pub fn new(little_endian: bool) -> Self {
        Self {
            buf: vec![0, u8::from(little_endian), 0, 0],
            little: little_endian,
            ros1: false,
        }
    }

    /// A writer of ROS 1 serialisation (little endian, unaligned, no header).
    pub fn ros1() -> Self {
        Self {
            buf: Vec::new(),
            little: true,
            ros1: true,
        }
    }

    /// Whether this writes ROS 1 serialisation.
    pub fn is_ros1(&self) -> bool {
        self.ros1
    }

    /// An `N`-byte primitive given in little-endian order, aligned to `N`, in the stream's order.
    fn put<const N: usize>(&mut self, mut le: [u8; N]) {
        self.align(N);
        if !self.little {
            le.reverse();
        }
        self.buf.extend_from_slice(&le);
    }

    fn align(&mut self, n: usize) {
        if self.ros1 {
            return;
        }
        let body = self.buf.len() - 4;
        self.buf.resize(4 + body.next_multiple_of(n), 0);
    }

    /// A `uint8`.
    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }

    /// A `bool`.
    pub fn bool(&mut self, v: bool) {
        self.buf.push(u8::from(v));
    }

    /// A `uint32`.
    pub fn u32(&mut self, v: u32) {
        self.put(v.to_le_bytes());
    }

    /// An `int32`.
    pub fn i32(&mut self, v: i32) {
        self.put(v.to_le_bytes());
    }

    /// A `float64`.
    pub fn f64(&mut self, v: f64) {
        self.put(v.to_le_bytes());
    }

    /// A fixed-size `float64[N]`.
    pub fn f64_array(&mut self, v: &[f64]) {
        for &x in v {
            self.f64(x);
        }
    }

    /// A `float64[]` sequence.
    pub fn f64_seq(&mut self, v: &[f64]) {
        self.u32(len_u32(v.len()));
        self.f64_array(v);
    }

    /// A `uint8[]` sequence.
    pub fn bytes(&mut self, v: &[u8]) {
        self.u32(len_u32(v.len()));
        self.buf.extend_from_slice(v);
    }

    /// A `string`.
    pub fn string(&mut self, v: &str) {
        if self.ros1 {
            self.u32(len_u32(v.len()));
            self.buf.extend_from_slice(v.as_bytes());
            return;
        }
        self.u32(len_u32(v.len() + 1));
        self.buf.extend_from_slice(v.as_bytes());
        self.buf.push(0);
    }

    /// The serialised message.
    pub fn finish(self) -> Vec<u8> {
        self.buf
    }
}

/// A length as CDR's `u32` (messages over 4 GiB cannot be written).
fn len_u32(n: usize) -> u32 {
    u32::try_from(n).unwrap_or(u32::MAX)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_both_byte_orders_with_alignment() -> Result<(), CdrError> {
        for little in [true, false] {
            let mut w = CdrWriter::new(little);
            w.u8(7);
            w.f64(1.5); // aligned to 8 after the header: 7 padding bytes
            w.string("abc");
            w.u32(42);
            w.bytes(&[1, 2, 3]);
            w.f64_seq(&[-2.0, 3.25]);
            w.bool(true);
            w.i32(-5);
            let data = w.finish();
            assert_eq!(data[1], u8::from(little));
            // u8 at 0, f64 at 8..16: 4 + 16 bytes so far.
            assert_eq!(data.len() % 4, 0);
            let mut r = CdrReader::new(&data)?;
            assert_eq!(r.is_little_endian(), little);
            assert_eq!(r.u8()?, 7);
            assert_eq!(r.f64()?, 1.5);
            assert_eq!(r.position(), 16);
            assert_eq!(r.string()?, "abc");
            assert_eq!(r.u32()?, 42);
            assert_eq!(r.bytes()?, &[1, 2, 3]);
            assert_eq!(r.f64_seq()?, vec![-2.0, 3.25]);
            assert!(r.bool()?);
            assert_eq!(r.i32()?, -5);
        }
        Ok(())
    }

    #[test]
    fn known_little_endian_bytes() -> Result<(), CdrError> {
        // int32 sec = 1, uint32 nanosec = 2, string "a".
        let data = [0, 1, 0, 0, 1, 0, 0, 0, 2, 0, 0, 0, 2, 0, 0, 0, b'a', 0];
        let mut r = CdrReader::new(&data)?;
        assert_eq!((r.i32()?, r.u32()?, r.string()?), (1, 2, "a".to_string()));
        Ok(())
    }

    #[test]
    fn ros1_is_unaligned_without_header_or_nul() -> Result<(), CdrError> {
        let mut w = CdrWriter::ros1();
        w.u8(7);
        w.f64(1.5);
        w.string("ab");
        w.u32(42);
        let data = w.finish();
        let mut expect = vec![7u8];
        expect.extend_from_slice(&1.5f64.to_le_bytes());
        expect.extend_from_slice(&[2, 0, 0, 0, b'a', b'b', 42, 0, 0, 0]);
        assert_eq!(data, expect);
        let mut r = CdrReader::ros1(&data);
        assert_eq!(r.u8()?, 7);
        assert_eq!(r.f64()?, 1.5);
        assert_eq!(r.string()?, "ab");
        assert_eq!(r.u32()?, 42);
        let err = CdrReader::ros1(&[5, 0, 0, 0, b'a']).string();
        assert!(matches!(err, Err(CdrError::Truncated { .. })), "{err:?}");
        Ok(())
    }

    #[test]
    fn bad_input_is_an_error_not_a_panic() {
        assert_eq!(
            CdrReader::new(&[0, 1]).err(),
            Some(CdrError::NoHeader { len: 2 })
        );
        assert_eq!(
            CdrReader::new(&[0, 3, 0, 0]).err(),
            Some(CdrError::Encapsulation(0, 3))
        );
        let short = [0, 1, 0, 0, 9, 0, 0, 0, b'a'];
        let err = CdrReader::new(&short).and_then(|mut r| r.string());
        assert!(matches!(err, Err(CdrError::Truncated { .. })), "{err:?}");
        let huge = [0, 1, 0, 0, 0xff, 0xff, 0xff, 0x7f];
        let err = CdrReader::new(&huge).and_then(|mut r| r.f64_seq());
        assert!(matches!(err, Err(CdrError::Truncated { .. })), "{err:?}");
        let unterminated = [0, 1, 0, 0, 1, 0, 0, 0, b'a'];
        let err = CdrReader::new(&unterminated).and_then(|mut r| r.string());
        assert_eq!(err, Err(CdrError::BadString { at: 0 }));
    }
}
