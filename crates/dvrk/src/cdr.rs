//! OMG CDR (XCDR1, little-endian), the encoding ROS 2 puts on the wire, written by hand so that
//! decoding bytes from the network never panics and every failure names the message and field.
//!
//! A serialized message is a 4-byte encapsulation header (`00 01 00 00`: CDR, little-endian)
//! followed by the body. Primitives are aligned to their own size, counted from the start of the
//! body; strings are a `u32` length (including a terminating NUL) and the bytes; sequences are a
//! `u32` element count and the elements.

use crate::DvrkError;

/// The encapsulation header of plain little-endian CDR.
pub const CDR_LE_HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// Appends CDR primitives to a body, aligning each to its size from the body's start.
#[derive(Debug, Default, Clone)]
pub struct CdrWriter {
    body: Vec<u8>,
}

impl CdrWriter {
    pub fn new() -> Self {
        Self::default()
    }

    /// The body written so far (without the encapsulation header).
    pub fn into_body(self) -> Vec<u8> {
        self.body
    }

    fn align(&mut self, n: usize) {
        while !self.body.len().is_multiple_of(n) {
            self.body.push(0);
        }
    }

    pub fn u8(&mut self, v: u8) {
        self.body.push(v);
    }

    pub fn bool(&mut self, v: bool) {
        self.body.push(u8::from(v));
    }

    pub fn u32(&mut self, v: u32) {
        self.align(4);
        self.body.extend_from_slice(&v.to_le_bytes());
    }

    pub fn i32(&mut self, v: i32) {
        self.align(4);
        self.body.extend_from_slice(&v.to_le_bytes());
    }

    pub fn f64(&mut self, v: f64) {
        self.align(8);
        self.body.extend_from_slice(&v.to_le_bytes());
    }

    /// A length prefix; lengths above `u32::MAX` cannot be sent and saturate (the reader then
    /// finds too few bytes and reports it).
    fn len(&mut self, n: usize) {
        self.u32(u32::try_from(n).unwrap_or(u32::MAX));
    }

    pub fn string(&mut self, v: &str) {
        self.len(v.len() + 1);
        self.body.extend_from_slice(v.as_bytes());
        self.body.push(0);
    }

    pub fn bytes(&mut self, v: &[u8]) {
        self.len(v.len());
        self.body.extend_from_slice(v);
    }

    pub fn f64_seq(&mut self, v: &[f64]) {
        self.len(v.len());
        for x in v {
            self.f64(*x);
        }
    }

    /// A fixed-size array: no length prefix.
    pub fn f64_array(&mut self, v: &[f64]) {
        for x in v {
            self.f64(*x);
        }
    }

    pub fn string_seq(&mut self, v: &[String]) {
        self.len(v.len());
        for s in v {
            self.string(s);
        }
    }
}

/// Reads CDR primitives from a body; every read names its field, every length is checked
/// against the bytes left before anything is allocated.
#[derive(Debug)]
pub struct CdrReader<'a> {
    body: &'a [u8],
    pos: usize,
    path: Vec<&'static str>,
}

impl<'a> CdrReader<'a> {
    /// A reader over a body (after the encapsulation header); `message` names the type in errors.
    pub fn new(body: &'a [u8], message: &'static str) -> Self {
        Self {
            body,
            pos: 0,
            path: vec![message],
        }
    }

    /// Bytes not read yet.
    pub fn remaining(&self) -> usize {
        self.body.len() - self.pos
    }

    fn field_path(&self, field: &str) -> String {
        let mut path = self.path.join(".");
        if !field.is_empty() {
            path.push('.');
            path.push_str(field);
        }
        path
    }

    /// Reads a nested message under `field` (its errors then read `outer.field.inner`).
    pub fn nested<T>(
        &mut self,
        field: &'static str,
        read: impl FnOnce(&mut Self) -> Result<T, DvrkError>,
    ) -> Result<T, DvrkError> {
        self.path.push(field);
        let result = read(self);
        self.path.pop();
        result
    }

    fn align(&mut self, n: usize, field: &str) -> Result<(), DvrkError> {
        let pad = (n - self.pos % n) % n;
        self.take(pad, field).map(|_| ())
    }

    fn take(&mut self, n: usize, field: &str) -> Result<&'a [u8], DvrkError> {
        if n > self.remaining() {
            return Err(DvrkError::Truncated {
                field: self.field_path(field),
                offset: self.pos,
                needed: n,
                available: self.remaining(),
            });
        }
        let slice = &self.body[self.pos..self.pos + n];
        self.pos += n;
        Ok(slice)
    }

    fn array<const N: usize>(&mut self, field: &str) -> Result<[u8; N], DvrkError> {
        let mut out = [0u8; N];
        out.copy_from_slice(self.take(N, field)?);
        Ok(out)
    }

    pub fn u8(&mut self, field: &str) -> Result<u8, DvrkError> {
        Ok(self.take(1, field)?[0])
    }

    /// A boolean; bytes other than 0 and 1 are refused (they mean the layout is wrong).
    pub fn bool(&mut self, field: &str) -> Result<bool, DvrkError> {
        match self.u8(field)? {
            0 => Ok(false),
            1 => Ok(true),
            other => Err(DvrkError::BadValue {
                field: self.field_path(field),
                reason: format!("boolean byte {other} is neither 0 nor 1"),
            }),
        }
    }

    pub fn u32(&mut self, field: &str) -> Result<u32, DvrkError> {
        self.align(4, field)?;
        Ok(u32::from_le_bytes(self.array(field)?))
    }

    pub fn i32(&mut self, field: &str) -> Result<i32, DvrkError> {
        self.align(4, field)?;
        Ok(i32::from_le_bytes(self.array(field)?))
    }

    pub fn f64(&mut self, field: &str) -> Result<f64, DvrkError> {
        self.align(8, field)?;
        Ok(f64::from_le_bytes(self.array(field)?))
    }

    /// A length prefix for elements of `element_size` bytes, checked against what is left.
    fn len(&mut self, field: &str, element_size: usize) -> Result<usize, DvrkError> {
        let n = self.u32(field)?;
        let needed = u64::from(n) * element_size as u64;
        if needed > self.remaining() as u64 {
            return Err(DvrkError::Length {
                field: self.field_path(field),
                length: u64::from(n),
                available: self.remaining(),
            });
        }
        Ok(n as usize)
    }

    pub fn string(&mut self, field: &str) -> Result<String, DvrkError> {
        let n = self.len(field, 1)?;
        // A zero length is not valid CDR (the NUL is counted) but some writers send it for "".
        if n == 0 {
            return Ok(String::new());
        }
        let raw = self.take(n, field)?;
        let (text, nul) = raw.split_at(n - 1);
        if nul != [0] {
            return Err(DvrkError::BadValue {
                field: self.field_path(field),
                reason: "string is not NUL-terminated".into(),
            });
        }
        String::from_utf8(text.to_vec()).map_err(|e| DvrkError::BadValue {
            field: self.field_path(field),
            reason: format!("string is not UTF-8: {e}"),
        })
    }

    pub fn bytes(&mut self, field: &str) -> Result<Vec<u8>, DvrkError> {
        let n = self.len(field, 1)?;
        Ok(self.take(n, field)?.to_vec())
    }

    pub fn f64_seq(&mut self, field: &str) -> Result<Vec<f64>, DvrkError> {
        let n = self.len(field, 8)?;
        (0..n).map(|_| self.f64(field)).collect()
    }

    pub fn f64_array<const N: usize>(&mut self, field: &str) -> Result<[f64; N], DvrkError> {
        let mut out = [0.0; N];
        for x in &mut out {
            *x = self.f64(field)?;
        }
        Ok(out)
    }

    pub fn string_seq(&mut self, field: &str) -> Result<Vec<String>, DvrkError> {
        // Each string takes at least its 4-byte length.
        let n = self.len(field, 4)?;
        (0..n).map(|_| self.string(field)).collect()
    }
}
