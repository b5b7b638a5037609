//! The shard reader: a dataset opened through its manifest.
//!
//! Random access by global row goes manifest offsets -> shard -> Parquet row
//! group, so reading one sample touches one row group of one file, which is
//! what a shuffling trainer or a mixer needs on datasets far larger than
//! memory. Range iteration streams row groups in order for sequential passes.
//! Each shard's Parquet footer is read once at open (schema, rows, row
//! groups); the decoded footers kept afterwards are bounded
//! ([`FOOTERS_KEPT`], least recently used out first), so a dataset of many
//! thousand shards costs its row-group offsets, not its footers.

use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::RecordBatch;
use arrow_schema::SchemaRef;
use parquet::arrow::arrow_reader::{
    ArrowReaderMetadata, ArrowReaderOptions, ParquetRecordBatchReaderBuilder,
};

use crate::lru::Lru;
use crate::manifest::{Manifest, RecordKind};
use crate::{fsio, schema_fingerprint, ShardError};

#[derive(Debug, Clone, Copy, Default)]
pub struct OpenOptions {
    /// Check every shard's size and xxh3 against the manifest while opening.
    pub verify: bool,
    /// Refuse the dataset unless it holds this record kind.
    pub expect_kind: Option<RecordKind>,
}

/// Outcome of a full checksum pass.
#[derive(Debug, Default)]
pub struct VerifyReport {
    pub shards_ok: usize,
    pub bytes_checked: u64,
    /// One entry per bad shard: the error names the file and the mismatch.
    pub failures: Vec<ShardError>,
}

impl VerifyReport {
    pub fn ok(&self) -> bool {
        self.failures.is_empty()
    }
}

/// Decoded Parquet footers a dataset keeps after opening, at most.
pub const FOOTERS_KEPT: usize = 256;

struct ShardMeta {
    path: PathBuf,
    /// Global row offset of each row group within the shard, plus the end.
    rg_offsets: Vec<u64>,
}

pub struct ShardDataset {
    dir: PathBuf,
    manifest: Manifest,
    schema: SchemaRef,
    shards: Vec<ShardMeta>,
    /// Decoded footers by shard, at most [`FOOTERS_KEPT`].
    footers: Lru<usize, ArrowReaderMetadata>,
}

impl ShardDataset {
    pub fn open(dir: &Path) -> Result<Self, ShardError> {
        Self::open_with(dir, OpenOptions::default())
    }

    pub fn open_with(dir: &Path, opts: OpenOptions) -> Result<Self, ShardError> {
        let manifest = Manifest::load(dir)?;
        let mpath = dir.join(crate::MANIFEST_FILE);
        if let Some(kind) = opts.expect_kind {
            if manifest.kind != kind {
                return Err(ShardError::Manifest {
                    path: mpath,
                    reason: format!("dataset holds {}, expected {kind}", manifest.kind),
                });
            }
        }
        if opts.verify {
            let report = verify_manifest(dir, &manifest);
            if let Some(first) = report.failures.into_iter().next() {
                return Err(first);
            }
        }
        let mut shards = Vec::with_capacity(manifest.shards.len());
        let footers = Lru::new(FOOTERS_KEPT);
        let mut schema: Option<SchemaRef> = None;
        for entry in &manifest.shards {
            let path = dir.join(&entry.file);
            let file = File::open(&path).map_err(|e| ShardError::io(&path, e))?;
            let meta = ArrowReaderMetadata::load(&file, ArrowReaderOptions::new())
                .map_err(|e| ShardError::parquet(&path, e))?;
            let fp = schema_fingerprint(meta.schema());
            if fp != manifest.schema_fingerprint {
                return Err(ShardError::Schema {
                    path,
                    reason: format!(
                        "fingerprint {fp} differs from the manifest's {}",
                        manifest.schema_fingerprint
                    ),
                });
            }
            let pq_rows = meta.metadata().file_metadata().num_rows() as u64;
            if pq_rows != entry.rows {
                return Err(ShardError::Manifest {
                    path: mpath,
                    reason: format!(
                        "{} holds {pq_rows} rows, manifest says {}",
                        entry.file, entry.rows
                    ),
                });
            }
            let mut rg_offsets = vec![entry.row_offset];
            for rg in meta.metadata().row_groups() {
                let last = *rg_offsets.last().expect("non-empty");
                rg_offsets.push(last + rg.num_rows() as u64);
            }
            schema.get_or_insert_with(|| meta.schema().clone());
            if footers.len() < FOOTERS_KEPT {
                footers.insert(shards.len(), meta, 1);
            }
            shards.push(ShardMeta { path, rg_offsets });
        }
        let schema = schema.unwrap_or_else(|| SchemaRef::new(arrow_schema::Schema::empty()));
        Ok(ShardDataset {
            dir: dir.to_path_buf(),
            manifest,
            schema,
            shards,
            footers,
        })
    }

    /// Shard `shard`'s footer: kept, or read again (and kept, the least
    /// recently used one out when [`FOOTERS_KEPT`] are).
    fn footer(&self, shard: usize) -> Result<ArrowReaderMetadata, ShardError> {
        self.footers.get_or_load(
            shard,
            |_| 1,
            || {
                let path = &self.shards[shard].path;
                let file = File::open(path).map_err(|e| ShardError::io(path, e))?;
                ArrowReaderMetadata::load(&file, ArrowReaderOptions::new())
                    .map_err(|e| ShardError::parquet(path, e))
            },
        )
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }
    pub fn schema(&self) -> &SchemaRef {
        &self.schema
    }
    pub fn len(&self) -> u64 {
        self.manifest.total_rows
    }
    pub fn is_empty(&self) -> bool {
        self.manifest.total_rows == 0
    }

    /// Re-hash every shard and compare with the manifest.
    pub fn verify(&self) -> VerifyReport {
        verify_manifest(&self.dir, &self.manifest)
    }

    fn locate(&self, row: u64) -> Result<(usize, usize), ShardError> {
        if row >= self.len() {
            return Err(ShardError::RowOutOfRange {
                row,
                total: self.len(),
            });
        }
        let s = self
            .manifest
            .shards
            .partition_point(|e| e.row_offset + e.rows <= row);
        let offs = &self.shards[s].rg_offsets;
        let rg = offs.partition_point(|&o| o <= row) - 1;
        Ok((s, rg))
    }

    fn read_row_group(&self, shard: usize, rg: usize) -> Result<RecordBatch, ShardError> {
        let sm = &self.shards[shard];
        let file = File::open(&sm.path).map_err(|e| ShardError::io(&sm.path, e))?;
        let rows = (sm.rg_offsets[rg + 1] - sm.rg_offsets[rg]) as usize;
        let reader = ParquetRecordBatchReaderBuilder::new_with_metadata(file, self.footer(shard)?)
            .with_row_groups(vec![rg])
            .with_batch_size(rows.max(1))
            .build()
            .map_err(|e| ShardError::parquet(&sm.path, e))?;
        let mut batches = Vec::new();
        for b in reader {
            batches.push(b.map_err(|e| ShardError::Arrow {
                path: sm.path.clone(),
                source: e,
            })?);
        }
        arrow_select_concat(&self.schema, &batches, &sm.path)
    }

    /// The row group holding global row `row`: `(shard, row group)` and
    /// the global index of its first row, for readers that cache groups.
    pub fn group_of(&self, row: u64) -> Result<((usize, usize), u64), ShardError> {
        let (s, rg) = self.locate(row)?;
        Ok(((s, rg), self.shards[s].rg_offsets[rg]))
    }

    /// Row group `rg` of shard `shard` (as [`ShardDataset::group_of`]
    /// names it), decoded whole.
    pub fn group(&self, (shard, rg): (usize, usize)) -> Result<RecordBatch, ShardError> {
        self.read_row_group(shard, rg)
    }

    /// One row by global index, as a one-row batch.
    pub fn row(&self, row: u64) -> Result<RecordBatch, ShardError> {
        let (s, rg) = self.locate(row)?;
        let batch = self.read_row_group(s, rg)?;
        let local = (row - self.shards[s].rg_offsets[rg]) as usize;
        Ok(batch.slice(local, 1))
    }

    /// Rows `[start, end)` in order, streamed one row group at a time.
    pub fn range(
        &self,
        start: u64,
        end: u64,
    ) -> impl Iterator<Item = Result<RecordBatch, ShardError>> + '_ {
        let end = end.min(self.len());
        let mut next = start;
        std::iter::from_fn(move || {
            if next >= end {
                return None;
            }
            let item = self.locate(next).and_then(|(s, rg)| {
                let offs = &self.shards[s].rg_offsets;
                let batch = self.read_row_group(s, rg)?;
                let lo = (next - offs[rg]) as usize;
                let hi = (end.min(offs[rg + 1]) - offs[rg]) as usize;
                next = offs[rg] + hi as u64;
                Ok(batch.slice(lo, hi - lo))
            });
            if item.is_err() {
                next = end;
            }
            Some(item)
        })
    }

    /// Every row, in order.
    pub fn iter(&self) -> impl Iterator<Item = Result<RecordBatch, ShardError>> + '_ {
        self.range(0, self.len())
    }
}

fn arrow_select_concat(
    schema: &SchemaRef,
    batches: &[RecordBatch],
    path: &Path,
) -> Result<RecordBatch, ShardError> {
    match batches.len() {
        0 => Ok(RecordBatch::new_empty(schema.clone())),
        1 => Ok(batches[0].clone()),
        _ => arrow_select::concat::concat_batches(schema, batches).map_err(|e| ShardError::Arrow {
            path: path.to_path_buf(),
            source: e,
        }),
    }
}

/// Check sizes first (cheap), then checksums, of every shard in a manifest.
pub(crate) fn verify_manifest(dir: &Path, manifest: &Manifest) -> VerifyReport {
    let mut report = VerifyReport::default();
    for entry in &manifest.shards {
        let path = dir.join(&entry.file);
        match fsio::file_xxh3(&path) {
            Err(e) => report.failures.push(e),
            Ok((bytes, _)) if bytes != entry.bytes => report.failures.push(ShardError::Size {
                path,
                expected: entry.bytes,
                actual: bytes,
            }),
            Ok((bytes, h)) if h != entry.xxh3 => {
                report.bytes_checked += bytes;
                report.failures.push(ShardError::Checksum {
                    path,
                    expected: entry.xxh3.clone(),
                    actual: h,
                })
            }
            Ok((bytes, _)) => {
                report.bytes_checked += bytes;
                report.shards_ok += 1;
            }
        }
    }
    report
}
