//! ROS 2 CDR (OMG XCDR1 as rosbag2 writes it): a 4-byte encapsulation header (`00 01` little
//! endian, `00 00` big endian, then two option bytes), then the fields, each primitive
//! aligned to its own size counted from the end of the header; strings are a u32 length that
//! counts the trailing NUL, sequences a u32 element count.

use crate::IngestError;

/// Reads one CDR message.
#[derive(Debug)]
pub struct CdrReader<'a> {
    buf: &'a [u8],
    pos: usize,
    little: bool,
}

fn bad(at: usize, reason: impl Into<String>) -> IngestError {
    IngestError::Cdr { at, reason: reason.into() }
}

impl<'a> CdrReader<'a> {
    pub fn new(data: &'a [u8]) -> Result<Self, IngestError> {
        if data.len() < 4 {
            return Err(bad(0, format!("{} bytes, shorter than the CDR header", data.len())));
        }
        let little = match (data[0], data[1]) {
            (0, 1) | (0, 3) => true,
            (0, 0) | (0, 2) => false,
            (a, b) => {
                return Err(bad(0, format!("unknown CDR encapsulation {a:02x} {b:02x}")));
            }
        };
        Ok(Self { buf: &data[4..], pos: 0, little })
    }

    fn align(&mut self, n: usize) {
        let r = self.pos % n;
        if r != 0 {
            self.pos += n - r;
        }
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], IngestError> {
        let end = self.pos.checked_add(n).filter(|e| *e <= self.buf.len()).ok_or_else(|| {
            bad(
                self.pos + 4,
                format!("needs {n} more bytes, {} left", self.buf.len().saturating_sub(self.pos)),
            )
        })?;
        let s = &self.buf[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn fixed<const N: usize>(&mut self) -> Result<[u8; N], IngestError> {
        self.align(N);
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        if self.little != cfg!(target_endian = "little") {
            a.reverse();
        }
        Ok(a)
    }

    pub fn u8(&mut self) -> Result<u8, IngestError> {
        Ok(self.take(1)?[0])
    }
    pub fn u32(&mut self) -> Result<u32, IngestError> {
        Ok(u32::from_ne_bytes(self.fixed()?))
    }
    pub fn i32(&mut self) -> Result<i32, IngestError> {
        Ok(i32::from_ne_bytes(self.fixed()?))
    }
    pub fn f32(&mut self) -> Result<f32, IngestError> {
        Ok(f32::from_ne_bytes(self.fixed()?))
    }
    pub fn f64(&mut self) -> Result<f64, IngestError> {
        Ok(f64::from_ne_bytes(self.fixed()?))
    }

    /// A sequence length, checked against what is left so a corrupt count cannot ask for
    /// gigabytes.
    fn len(&mut self, elem: usize) -> Result<usize, IngestError> {
        let n = self.u32()? as usize;
        let left = self.buf.len().saturating_sub(self.pos);
        if n.saturating_mul(elem) > left {
            return Err(bad(
                self.pos + 4,
                format!("a length of {n} exceeds the {left} bytes left"),
            ));
        }
        Ok(n)
    }

    pub fn string(&mut self) -> Result<String, IngestError> {
        let n = self.len(1)?;
        let at = self.pos;
        let raw = self.take(n)?;
        let raw = raw.strip_suffix(&[0]).unwrap_or(raw);
        String::from_utf8(raw.to_vec()).map_err(|_| bad(at + 4, "a string is not UTF-8"))
    }

    pub fn bytes(&mut self) -> Result<Vec<u8>, IngestError> {
        let n = self.len(1)?;
        Ok(self.take(n)?.to_vec())
    }

    pub fn f32_seq(&mut self) -> Result<Vec<f32>, IngestError> {
        let n = self.len(4)?;
        (0..n).map(|_| self.f32()).collect()
    }

    pub fn f64_array(&mut self, n: usize) -> Result<Vec<f64>, IngestError> {
        (0..n).map(|_| self.f64()).collect()
    }
}

/// Writes one CDR message, little endian.
#[derive(Debug, Default)]
pub struct CdrWriter {
    buf: Vec<u8>,
}

impl CdrWriter {
    pub fn new() -> Self {
        Self { buf: vec![0, 1, 0, 0] }
    }
    fn align(&mut self, n: usize) {
        while !(self.buf.len() - 4).is_multiple_of(n) {
            self.buf.push(0);
        }
    }
    pub fn u8(&mut self, v: u8) -> &mut Self {
        self.buf.push(v);
        self
    }
    pub fn u32(&mut self, v: u32) -> &mut Self {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }
    pub fn i32(&mut self, v: i32) -> &mut Self {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }
    pub fn f32(&mut self, v: f32) -> &mut Self {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }
    pub fn f64(&mut self, v: f64) -> &mut Self {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }
    pub fn string(&mut self, s: &str) -> &mut Self {
        self.u32(s.len() as u32 + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
        self
    }
    pub fn bytes(&mut self, b: &[u8]) -> &mut Self {
        self.u32(b.len() as u32);
        self.buf.extend_from_slice(b);
        self
    }
    pub fn f32_seq(&mut self, v: &[f32]) -> &mut Self {
        self.u32(v.len() as u32);
        for x in v {
            self.f32(*x);
        }
        self
    }
    pub fn finish(self) -> Vec<u8> {
        self.buf
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_with_alignment() {
        let mut w = CdrWriter::new();
        w.u8(7).f64(1.5).string("abc").u32(9).f32_seq(&[1.0, 2.0]).bytes(&[1, 2, 3]).i32(-4);
        let b = w.finish();
        // u8 at 0, f64 aligned to 8.
        assert_eq!(&b[4..5], &[7]);
        assert_eq!(&b[12..20], &1.5f64.to_le_bytes());
        let mut r = CdrReader::new(&b).unwrap();
        assert_eq!(r.u8().unwrap(), 7);
        assert_eq!(r.f64().unwrap(), 1.5);
        assert_eq!(r.string().unwrap(), "abc");
        assert_eq!(r.u32().unwrap(), 9);
        assert_eq!(r.f32_seq().unwrap(), vec![1.0, 2.0]);
        assert_eq!(r.bytes().unwrap(), vec![1, 2, 3]);
        assert_eq!(r.i32().unwrap(), -4);
    }

    #[test]
    fn big_endian_and_bad_input() {
        let b = [0u8, 0, 0, 0, 0, 0, 0, 5];
        assert_eq!(CdrReader::new(&b).unwrap().u32().unwrap(), 5);
        assert!(CdrReader::new(&[0, 1]).is_err());
        assert!(CdrReader::new(&[9, 9, 0, 0]).unwrap_err().to_string().contains("encapsulation"));
        // A string length far beyond the buffer is an error, not an allocation.
        let mut w = CdrWriter::new();
        w.u32(u32::MAX);
        let e = CdrReader::new(&w.finish()).unwrap().string().unwrap_err();
        assert!(e.to_string().contains("exceeds"), "{e}");
    }
}
