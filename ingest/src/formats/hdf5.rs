//! HDF5 reading shared by the AgiBot and ALOHA sources.
//!
//! Everything here returns `Result<_, String>` with a reason that names the
//! dataset key; the sources wrap it into an [`IngestError`] naming the file
//! and episode (and frame, where one applies).
//!
//! Rules every reader relies on:
//!
//! * A dataset that is missing, or present but **empty** (any dimension 0,
//!   as AgiBot World writes `(0,)` for unrecorded keys), is *absent*:
//!   [`H5::shape`] returns `None` for both.
//! * Shapes are never trusted to allocate: before a dataset is read, its
//!   size in bytes is checked against the size of the file (uncompressed
//!   data must fit in the file; compressed data may expand at most
//!   [`MAX_EXPANSION`] times), so a corrupt header cannot make the reader
//!   allocate terabytes.
//! * HDF5 library errors (truncated files, bad headers, failed filters) come
//!   back as errors, never panics; the library's own error printing is
//!   silenced by `hdf5-metno`.

use std::path::{Path, PathBuf};

use hdf5::types::TypeDescriptor;
use shards::InputFile;

use crate::IngestError;

/// How much larger than the whole file a compressed dataset may be.
pub(crate) const MAX_EXPANSION: u64 = 256;

/// The largest single row [`H5::read_u8_row`] reads (a 4K RGB frame is 25 MB).
pub(crate) const MAX_ROW_BYTES: u64 = 256 << 20;

/// A numeric dataset read as f64, row-major.
#[derive(Debug, Clone)]
pub(crate) struct Matrix {
    pub shape: Vec<usize>,
    pub data: Vec<f64>,
}

impl Matrix {
    pub fn rows(&self) -> usize {
        self.shape.first().copied().unwrap_or(0)
    }
    /// Values per row (the product of the trailing dimensions; 1 for 1-D).
    pub fn width(&self) -> usize {
        self.shape.iter().skip(1).product()
    }
    pub fn row(&self, r: usize) -> &[f64] {
        let w = self.width();
        &self.data[r * w..(r + 1) * w]
    }
    /// `(row, column, value)` of the first non-finite value.
    pub fn first_non_finite(&self) -> Option<(usize, usize, f64)> {
        let w = self.width().max(1);
        self.data
            .iter()
            .position(|v| !v.is_finite())
            .map(|p| (p / w, p % w, self.data[p]))
    }
}

pub(crate) fn shape_text(shape: &[usize]) -> String {
    match shape {
        [one] => format!("({one},)"),
        s => format!(
            "({})",
            s.iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join(",")
        ),
    }
}

/// Shape and values of an integer dataset.
pub(crate) type Ints = (Vec<usize>, Vec<i64>);

/// An open HDF5 file.
pub(crate) struct H5 {
    file: hdf5::File,
    len: u64,
}

impl H5 {
    pub fn open(path: &Path) -> Result<H5, String> {
        let len = std::fs::metadata(path)
            .map_err(|e| format!("cannot read the file: {e}"))?
            .len();
        let file = hdf5::File::open(path).map_err(|e| format!("not a readable HDF5 file: {e}"))?;
        Ok(H5 { file, len })
    }

    fn dataset(&self, key: &str) -> Result<Option<hdf5::Dataset>, String> {
        if !self.file.link_exists(key) {
            return Ok(None);
        }
        self.file
            .dataset(key)
            .map(Some)
            .map_err(|e| format!("{key}: not a readable dataset: {e}"))
    }

    /// Whether a group exists at `key`.
    pub fn has_group(&self, key: &str) -> bool {
        self.file.link_exists(key) && self.file.group(key).is_ok()
    }

    /// Names directly under a group, sorted.
    pub fn members(&self, key: &str) -> Result<Vec<String>, String> {
        let g = self
            .file
            .group(key)
            .map_err(|e| format!("{key}: not a readable group: {e}"))?;
        let mut names = g
            .member_names()
            .map_err(|e| format!("{key}: cannot list the group: {e}"))?;
        names.sort();
        Ok(names)
    }

    /// Shape and element type, `None` when missing or empty.
    pub fn shape(&self, key: &str) -> Result<Option<(Vec<usize>, TypeDescriptor)>, String> {
        let Some(ds) = self.dataset(key)? else {
            return Ok(None);
        };
        let shape = ds
            .get_shape()
            .map_err(|e| format!("{key}: cannot read the shape: {e}"))?;
        if shape.is_empty() || shape.contains(&0) {
            return Ok(None);
        }
        let dtype = ds
            .dtype()
            .and_then(|t| t.to_descriptor())
            .map_err(|e| format!("{key}: unsupported element type: {e}"))?;
        Ok(Some((shape, dtype)))
    }

    /// Check that the stored size of `ds` is bounded by the file size (see
    /// the module doc); returns the number of values.
    fn check_size(&self, key: &str, ds: &hdf5::Dataset, shape: &[usize]) -> Result<usize, String> {
        let elems = shape
            .iter()
            .try_fold(1u64, |a, &d| a.checked_mul(d as u64))
            .ok_or_else(|| format!("{key}: shape {} overflows", shape_text(shape)))?;
        let elem = ds.dtype().map(|t| t.size()).unwrap_or(8).max(1) as u64;
        let bytes = elems.saturating_mul(elem);
        let compressed = !ds.filters().is_empty();
        let limit = if compressed {
            self.len.saturating_mul(MAX_EXPANSION)
        } else {
            self.len
        };
        if bytes > limit {
            return Err(format!(
                "{key}: shape {} is {bytes} bytes of data but the file has only {} bytes{} \
                 (corrupt header?)",
                shape_text(shape),
                self.len,
                if compressed {
                    format!(" (at most {MAX_EXPANSION}x that when compressed)")
                } else {
                    String::new()
                }
            ));
        }
        Ok(elems as usize)
    }

    /// Row `r` of a uint8 dataset (every other dimension), flattened.
    /// Rows are at most [`MAX_ROW_BYTES`].
    pub fn read_u8_row(&self, key: &str, r: usize) -> Result<Vec<u8>, String> {
        let ds = self
            .dataset(key)?
            .ok_or_else(|| format!("{key} is missing"))?;
        let shape = ds
            .get_shape()
            .map_err(|e| format!("{key}: cannot read the shape: {e}"))?;
        // One row, bounded by itself rather than by the file: a chunked
        // dataset's unwritten rows read as its fill value.
        let row_bytes = shape
            .iter()
            .skip(1)
            .try_fold(1u64, |a, &d| a.checked_mul(d as u64));
        if row_bytes.is_none_or(|b| b > MAX_ROW_BYTES) {
            return Err(format!(
                "{key}: rows of shape {} are over {MAX_ROW_BYTES} bytes",
                shape_text(&shape[1..])
            ));
        }
        if shape.first().is_none_or(|&n| r >= n) {
            return Err(format!(
                "{key} has no row {r} (shape {})",
                shape_text(&shape)
            ));
        }
        let mut parts: Vec<hdf5::SliceOrIndex> = vec![r.into()];
        parts.extend((1..shape.len()).map(|_| hdf5::SliceOrIndex::from(..)));
        let row = ds
            .read_slice::<u8, _, ndarray::IxDyn>(hdf5::Hyperslab::from(parts))
            .map_err(|e| format!("{key}: reading row {r} failed: {e}"))?;
        Ok(row.iter().copied().collect())
    }

    /// A numeric dataset as f64 (integers and float32 are converted), or
    /// `None` when missing or empty.
    pub fn read_f64(&self, key: &str) -> Result<Option<Matrix>, String> {
        let Some((shape, dtype)) = self.shape(key)? else {
            return Ok(None);
        };
        if !matches!(
            dtype,
            TypeDescriptor::Float(_)
                | TypeDescriptor::Integer(_)
                | TypeDescriptor::Unsigned(_)
                | TypeDescriptor::Boolean
        ) {
            return Err(format!("{key}: element type {dtype} is not numeric"));
        }
        let ds = self.dataset(key)?.expect("shape found it");
        let n = self.check_size(key, &ds, &shape)?;
        let data: Vec<f64> = ds
            .read_raw::<f64>()
            .map_err(|e| format!("{key}: read failed: {e}"))?;
        if data.len() != n {
            return Err(format!(
                "{key}: read {} values for shape {}",
                data.len(),
                shape_text(&shape)
            ));
        }
        Ok(Some(Matrix { shape, data }))
    }

    /// An integer dataset as i64 (exact, for nanosecond timestamps and
    /// frame indices), or `None` when missing or empty.
    pub fn read_i64(&self, key: &str) -> Result<Option<Ints>, String> {
        let Some((shape, dtype)) = self.shape(key)? else {
            return Ok(None);
        };
        if !matches!(
            dtype,
            TypeDescriptor::Integer(_) | TypeDescriptor::Unsigned(_)
        ) {
            return Err(format!("{key}: element type {dtype}, expected integers"));
        }
        let ds = self.dataset(key)?.expect("shape found it");
        let n = self.check_size(key, &ds, &shape)?;
        let data: Vec<i64> = ds
            .read_raw::<i64>()
            .map_err(|e| format!("{key}: read failed: {e}"))?;
        if data.len() != n {
            return Err(format!(
                "{key}: read {} values for shape {}",
                data.len(),
                shape_text(&shape)
            ));
        }
        Ok(Some((shape, data)))
    }
}

/// Size and xxh3 of a whole file, streamed (never held in memory).
pub(crate) fn hash_file(path: &Path, rel: String) -> Result<InputFile, IngestError> {
    let (bytes, xxh3) = shards::fsio::file_xxh3(path)?;
    Ok(InputFile {
        path: rel,
        bytes,
        xxh3,
    })
}

/// The episode-level error of a file.
pub(crate) fn episode_err(
    path: &Path,
    episode: i64,
    frame: Option<usize>,
    reason: impl Into<String>,
) -> IngestError {
    IngestError::Episode {
        path: PathBuf::from(path),
        episode,
        frame,
        reason: reason.into(),
    }
}
