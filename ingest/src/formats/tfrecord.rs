//! TFRecord framing and CRC32C, without TensorFlow.
//!
//! A TFRecord file is a sequence of records, each
//!
//! ```text
//! u64 LE  length
//! u32 LE  masked CRC32C of the 8 length bytes
//! [u8]    data (length bytes)
//! u32 LE  masked CRC32C of the data
//! ```
//!
//! with `masked(crc) = ((crc >> 15) | (crc << 17)) + 0xa282ead8` (wrapping).
//! Both checksums are verified, and a length is checked against what is left
//! of the file before anything is allocated, so a damaged length field can
//! never turn into a huge allocation. Errors are plain reasons here; the
//! caller adds the file and record index.

use std::io::{Read, Seek};

/// Bytes of framing around each record's data (length, its CRC, data CRC).
pub const FRAMING_BYTES: u64 = 16;
const HEADER_BYTES: u64 = 12;
const MASK_DELTA: u32 = 0xa282_ead8;

/// CRC32C (Castagnoli, reflected polynomial 0x82f63b78), slice-by-8 tables.
const CRC_TABLES: [[u32; 256]; 8] = make_tables();

const fn make_tables() -> [[u32; 256]; 8] {
    let mut t = [[0u32; 256]; 8];
    let mut i = 0;
    while i < 256 {
        let mut c = i as u32;
        let mut k = 0;
        while k < 8 {
            c = if c & 1 != 0 {
                (c >> 1) ^ 0x82f6_3b78
            } else {
                c >> 1
            };
            k += 1;
        }
        t[0][i] = c;
        i += 1;
    }
    let mut i = 0;
    while i < 256 {
        let mut s = 1;
        while s < 8 {
            let prev = t[s - 1][i];
            t[s][i] = (prev >> 8) ^ t[0][(prev & 0xff) as usize];
            s += 1;
        }
        i += 1;
    }
    t
}

/// Continue a CRC32C over `data` (start with `crc = 0`).
pub fn crc32c_update(crc: u32, data: &[u8]) -> u32 {
    let t = &CRC_TABLES;
    let mut c = !crc;
    let mut chunks = data.chunks_exact(8);
    for b in &mut chunks {
        let lo = c ^ u32::from_le_bytes([b[0], b[1], b[2], b[3]]);
        c = t[7][(lo & 0xff) as usize]
            ^ t[6][((lo >> 8) & 0xff) as usize]
            ^ t[5][((lo >> 16) & 0xff) as usize]
            ^ t[4][(lo >> 24) as usize]
            ^ t[3][b[4] as usize]
            ^ t[2][b[5] as usize]
            ^ t[1][b[6] as usize]
            ^ t[0][b[7] as usize];
    }
    for &b in chunks.remainder() {
        c = (c >> 8) ^ t[0][((c ^ b as u32) & 0xff) as usize];
    }
    !c
}

/// CRC32C of `data`.
pub fn crc32c(data: &[u8]) -> u32 {
    crc32c_update(0, data)
}

/// The masked form TFRecord stores.
pub fn mask(crc: u32) -> u32 {
    crc.rotate_right(15).wrapping_add(MASK_DELTA)
}

/// Masked CRC32C of `data`, as stored in a TFRecord file.
pub fn masked_crc32c(data: &[u8]) -> u32 {
    mask(crc32c(data))
}

/// Frame `data` as one TFRecord (used by tests and fixtures).
pub fn frame(data: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(data.len() + FRAMING_BYTES as usize);
    let len = (data.len() as u64).to_le_bytes();
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc32c(&len).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked_crc32c(data).to_le_bytes());
    out
}

/// Read as many bytes as are available up to `buf.len()`; returns the count
/// (less than `buf.len()` only at end of file).
fn read_full<R: Read>(r: &mut R, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

/// Why a record could not be read.
#[derive(Debug)]
pub enum RecordError {
    /// The file could not be read at all.
    Io(std::io::Error),
    /// The framing is broken: this record and everything after it in the
    /// file cannot be located.
    Framing(String),
    /// The record was located but its data is damaged; later records can
    /// still be found.
    Data(String),
}

impl std::fmt::Display for RecordError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RecordError::Io(e) => write!(f, "read error: {e}"),
            RecordError::Framing(r) | RecordError::Data(r) => f.write_str(r),
        }
    }
}

/// Sequential reader of a TFRecord file's framing. `offset` is where the next
/// record starts; `remaining` is computed from the file size taken at open.
pub struct RecordReader<R> {
    inner: R,
    offset: u64,
    file_len: u64,
}

impl<R: Read> RecordReader<R> {
    pub fn new(inner: R, file_len: u64) -> Self {
        RecordReader {
            inner,
            offset: 0,
            file_len,
        }
    }

    /// Byte offset of the next record header.
    pub fn offset(&self) -> u64 {
        self.offset
    }

    pub fn inner_mut(&mut self) -> &mut R {
        &mut self.inner
    }

    pub fn into_inner(self) -> R {
        self.inner
    }

    /// Read and check the next header. `Ok(None)` at a clean end of file.
    /// The returned length is known to fit in what is left of the file
    /// (data and its CRC included).
    pub fn next_header(&mut self) -> Result<Option<u64>, RecordError> {
        let at = self.offset;
        let mut h = [0u8; HEADER_BYTES as usize];
        let n = read_full(&mut self.inner, &mut h).map_err(RecordError::Io)?;
        if n == 0 {
            return Ok(None);
        }
        if n < h.len() {
            return Err(RecordError::Framing(format!(
                "truncated record header at byte {at}: {n} of 12 bytes before end of file"
            )));
        }
        let len_bytes: [u8; 8] = h[..8].try_into().expect("8 bytes");
        let stored = u32::from_le_bytes(h[8..].try_into().expect("4 bytes"));
        let want = masked_crc32c(&len_bytes);
        if stored != want {
            return Err(RecordError::Framing(format!(
                "length CRC mismatch at byte {at} (stored {stored:#010x}, computed {want:#010x}): \
                 the length field is damaged"
            )));
        }
        let len = u64::from_le_bytes(len_bytes);
        let left = self.file_len.saturating_sub(at + HEADER_BYTES);
        if len > left || left - len < 4 {
            return Err(RecordError::Framing(format!(
                "record at byte {at} claims {len} data bytes but only {left} bytes remain in the \
                 file (data + 4-byte CRC): truncated file or damaged length"
            )));
        }
        self.offset = at + HEADER_BYTES;
        Ok(Some(len))
    }

    /// Read the data of a record whose header was just read, verify its CRC.
    pub fn read_data(&mut self, len: u64) -> Result<Vec<u8>, RecordError> {
        let at = self.offset;
        // `len` was checked against the file size in `next_header`.
        let mut data = vec![0u8; len as usize];
        let n = read_full(&mut self.inner, &mut data).map_err(RecordError::Io)?;
        if (n as u64) < len {
            return Err(RecordError::Framing(format!(
                "record data at byte {at} is truncated: {n} of {len} bytes (the file shrank?)"
            )));
        }
        let mut c = [0u8; 4];
        if read_full(&mut self.inner, &mut c).map_err(RecordError::Io)? < 4 {
            return Err(RecordError::Framing(format!(
                "record data CRC at byte {} is truncated",
                at + len
            )));
        }
        self.offset = at + len + 4;
        let stored = u32::from_le_bytes(c);
        let want = masked_crc32c(&data);
        if stored != want {
            return Err(RecordError::Data(format!(
                "data CRC mismatch ({len} bytes at byte {at}; stored {stored:#010x}, computed \
                 {want:#010x}): the record is damaged"
            )));
        }
        Ok(data)
    }

    /// Pass over a record's data (and CRC) without checking it, by reading
    /// (so a hashing reader sees every byte).
    pub fn skip_data_by_reading(&mut self, len: u64) -> Result<(), RecordError> {
        let want = len + 4;
        let n = std::io::copy(&mut (&mut self.inner).take(want), &mut std::io::sink())
            .map_err(RecordError::Io)?;
        if n < want {
            return Err(RecordError::Framing(format!(
                "record data at byte {} is truncated (the file shrank?)",
                self.offset
            )));
        }
        self.offset += want;
        Ok(())
    }
}

impl<R: Read + Seek> RecordReader<R> {
    /// Continue at the record header at byte `offset` (one found by an
    /// earlier walk of the same file).
    pub fn seek_to(&mut self, offset: u64) -> Result<(), RecordError> {
        self.inner
            .seek(std::io::SeekFrom::Start(offset))
            .map_err(RecordError::Io)?;
        self.offset = offset;
        Ok(())
    }

    /// Move to the next record after the data of the record whose header was
    /// just read. `consumed` is how many data bytes the caller has read since
    /// the header (a relative seek then keeps a `BufReader`'s buffer); `None`
    /// when unknown (an absolute seek).
    pub fn skip_data_by_seeking(
        &mut self,
        len: u64,
        consumed: Option<u64>,
    ) -> Result<(), RecordError> {
        let next = self.offset + len + 4;
        match consumed {
            Some(c) if c <= len => self.inner.seek_relative((len + 4 - c) as i64),
            _ => self.inner.seek(std::io::SeekFrom::Start(next)).map(|_| ()),
        }
        .map_err(RecordError::Io)?;
        self.offset = next;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Cursor;

    #[test]
    fn crc32c_known_vectors() {
        assert_eq!(crc32c(b"123456789"), 0xe306_9283);
        assert_eq!(crc32c(b""), 0);
        // RFC 3720 B.4: 32 bytes of zeros, of 0xff.
        assert_eq!(crc32c(&[0u8; 32]), 0x8a91_36aa);
        assert_eq!(crc32c(&[0xffu8; 32]), 0x62a8_ab43);
        // Incremental equals one-shot, across the 8-byte blocks.
        let data: Vec<u8> = (0..1000u32).map(|i| (i * 7 + 3) as u8).collect();
        let (a, b) = data.split_at(13);
        assert_eq!(crc32c_update(crc32c(a), b), crc32c(&data));
        // Bytewise reference.
        let mut c = !0u32;
        for &x in &data {
            c = (c >> 8) ^ CRC_TABLES[0][((c ^ x as u32) & 0xff) as usize];
        }
        assert_eq!(!c, crc32c(&data));
    }

    #[test]
    #[allow(clippy::manual_rotate)] // spelled out as TFRecord defines it
    fn mask_matches_the_tfrecord_definition() {
        let c = 0x1234_5678u32;
        assert_eq!(mask(c), ((c >> 15) | (c << 17)).wrapping_add(0xa282_ead8));
    }

    fn file(records: &[&[u8]]) -> Vec<u8> {
        records.iter().flat_map(|r| frame(r)).collect()
    }

    #[test]
    fn reads_framed_records_and_detects_damage() {
        let bytes = file(&[b"hello", b"", b"world!"]);
        let mut r = RecordReader::new(Cursor::new(bytes.clone()), bytes.len() as u64);
        let mut got = Vec::new();
        while let Some(len) = r.next_header().unwrap() {
            got.push(r.read_data(len).unwrap());
        }
        assert_eq!(got, vec![b"hello".to_vec(), vec![], b"world!".to_vec()]);

        // Data byte flipped: a data error, the next record is still found.
        let mut bad = bytes.clone();
        bad[12] ^= 1;
        let mut r = RecordReader::new(Cursor::new(bad.clone()), bad.len() as u64);
        let len = r.next_header().unwrap().unwrap();
        let e = r.read_data(len).unwrap_err();
        assert!(
            matches!(e, RecordError::Data(_)) && e.to_string().contains("data CRC"),
            "{e}"
        );
        assert_eq!(r.next_header().unwrap(), Some(0));

        // Length field damaged: the length CRC catches it.
        let mut bad = bytes.clone();
        bad[3] = 0x7f;
        let mut r = RecordReader::new(Cursor::new(bad.clone()), bad.len() as u64);
        let e = r.next_header().unwrap_err();
        assert!(e.to_string().contains("length CRC mismatch"), "{e}");

        // A huge length with a valid CRC: refused before any allocation.
        let mut bad = bytes.clone();
        let huge = (1u64 << 60).to_le_bytes();
        bad[..8].copy_from_slice(&huge);
        bad[8..12].copy_from_slice(&masked_crc32c(&huge).to_le_bytes());
        let mut r = RecordReader::new(Cursor::new(bad.clone()), bad.len() as u64);
        let e = r.next_header().unwrap_err();
        assert!(e.to_string().contains("only"), "{e}");

        // Truncated inside the data, and inside a header.
        for cut in [bytes.len() - 3, 5 + 16 + 4] {
            let t = &bytes[..cut];
            let mut r = RecordReader::new(Cursor::new(t.to_vec()), t.len() as u64);
            let mut err = None;
            loop {
                match r.next_header() {
                    Ok(Some(len)) => {
                        if let Err(e) = r.read_data(len) {
                            err = Some(e);
                            break;
                        }
                    }
                    Ok(None) => break,
                    Err(e) => {
                        err = Some(e);
                        break;
                    }
                }
            }
            let e = err.expect("truncation is detected");
            assert!(matches!(e, RecordError::Framing(_)), "{e}");
        }
    }
}
