//! The shard writer: record batches in, bounded, checksummed Parquet files out.
//!
//! Shard boundaries depend only on the rows written and the limits, never on
//! timing or thread count, so the same input always yields the same files.
//! Each file is written under `*.tmp`, fsynced and renamed when closed; its
//! checksum is computed while writing, so publishing costs no second read.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use arrow_array::RecordBatch;
use arrow_schema::DataType;
use arrow_schema::SchemaRef;
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::schema::types::ColumnPath;
use serde::{Deserialize, Serialize};

use crate::fsio::{self, HashingWriter};
use crate::ShardError;

/// Size bounds of one shard. Defaults suit training data: a few hundred MiB
/// per file at most, row groups small enough that random access reads little.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ShardLimits {
    /// Maximum rows in one shard file.
    pub max_rows: u64,
    /// A shard is closed once its size reaches this many bytes (checked after
    /// each row group, so a file may exceed it by at most one row group).
    pub max_bytes: u64,
    /// Rows per Parquet row group: the granularity of random access.
    pub row_group_rows: usize,
    /// zstd level for every column.
    pub zstd_level: i32,
}

impl Default for ShardLimits {
    fn default() -> Self {
        ShardLimits {
            max_rows: 65_536,
            max_bytes: 256 << 20,
            row_group_rows: 1024,
            zstd_level: 3,
        }
    }
}

impl ShardLimits {
    pub fn validate(&self) -> Result<(), String> {
        if self.max_rows == 0 {
            return Err("max_rows must be at least 1".into());
        }
        if self.max_bytes < 4096 {
            return Err(format!(
                "max_bytes must be at least 4096, got {}",
                self.max_bytes
            ));
        }
        if self.row_group_rows == 0 {
            return Err("row_group_rows must be at least 1".into());
        }
        if !(1..=22).contains(&self.zstd_level) {
            return Err(format!(
                "zstd_level must be in 1..=22, got {}",
                self.zstd_level
            ));
        }
        Ok(())
    }
}

/// A closed, published shard file.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct WrittenShard {
    pub file: String,
    pub rows: u64,
    pub bytes: u64,
    pub xxh3: String,
}

struct OpenShard {
    writer: ArrowWriter<HashingWriter<BufWriter<File>>>,
    name: String,
    tmp: PathBuf,
    rows: u64,
}

/// Writes shards named `<prefix>-<part:04>.parquet` into one directory.
pub struct ShardWriter {
    dir: PathBuf,
    prefix: String,
    schema: SchemaRef,
    limits: ShardLimits,
    props: WriterProperties,
    current: Option<OpenShard>,
    next_part: usize,
    written: Vec<WrittenShard>,
}

impl ShardWriter {
    pub fn new(
        dir: &Path,
        prefix: &str,
        schema: SchemaRef,
        limits: ShardLimits,
    ) -> Result<Self, ShardError> {
        limits.validate().map_err(ShardError::Invalid)?;
        crate::check_shard_name(prefix).map_err(ShardError::Invalid)?;
        std::fs::create_dir_all(dir).map_err(|e| ShardError::io(dir, e))?;
        let level = ZstdLevel::try_new(limits.zstd_level)
            .map_err(|e| ShardError::Invalid(e.to_string()))?;
        // Dictionaries pay off only for the repetitive string columns (dataset,
        // embodiment, instruction); on float vectors the dictionary attempt
        // costs more time than the whole zstd pass and never wins.
        // Min/max statistics likewise help only on scalar columns (row-group
        // pruning by episode or frame), not inside vectors.
        let mut builder = WriterProperties::builder()
            .set_compression(Compression::ZSTD(level))
            .set_max_row_group_row_count(Some(limits.row_group_rows))
            .set_dictionary_enabled(false)
            .set_statistics_enabled(EnabledStatistics::None);
        for f in schema.fields() {
            let col = || ColumnPath::from(f.name().as_str());
            if f.data_type().is_primitive() || matches!(f.data_type(), DataType::Utf8) {
                builder = builder.set_column_statistics_enabled(col(), EnabledStatistics::Chunk);
            }
            if matches!(f.data_type(), DataType::Utf8) {
                builder = builder.set_column_dictionary_enabled(col(), true);
            }
        }
        let props = builder.build();
        Ok(ShardWriter {
            dir: dir.to_path_buf(),
            prefix: prefix.to_string(),
            schema,
            limits,
            props,
            current: None,
            next_part: 0,
            written: Vec::new(),
        })
    }

    pub fn schema(&self) -> &SchemaRef {
        &self.schema
    }

    fn open_next(&mut self) -> Result<(), ShardError> {
        let name = format!("{}-{:04}.parquet", self.prefix, self.next_part);
        self.next_part += 1;
        let final_path = self.dir.join(&name);
        let tmp = fsio::tmp_path(&final_path);
        let file = File::create(&tmp).map_err(|e| ShardError::io(&tmp, e))?;
        let sink = HashingWriter::new(BufWriter::with_capacity(1 << 20, file));
        let writer = ArrowWriter::try_new(sink, self.schema.clone(), Some(self.props.clone()))
            .map_err(|e| ShardError::parquet(&tmp, e))?;
        self.current = Some(OpenShard {
            writer,
            name,
            tmp,
            rows: 0,
        });
        Ok(())
    }

    fn close_current(&mut self) -> Result<(), ShardError> {
        let Some(open) = self.current.take() else {
            return Ok(());
        };
        let sink = open
            .writer
            .into_inner()
            .map_err(|e| ShardError::parquet(&open.tmp, e))?;
        let (buf, bytes, xxh3) = sink.finish();
        let file = buf
            .into_inner()
            .map_err(|e| ShardError::io(&open.tmp, e.into_error()))?;
        file.sync_all().map_err(|e| ShardError::io(&open.tmp, e))?;
        drop(file);
        crate::crash::point("shard.before_publish");
        fsio::publish(&open.tmp, &self.dir.join(&open.name))?;
        self.written.push(WrittenShard {
            file: open.name,
            rows: open.rows,
            bytes,
            xxh3,
        });
        Ok(())
    }

    /// Append a batch; it may be split across shard files.
    pub fn write(&mut self, batch: &RecordBatch) -> Result<(), ShardError> {
        if batch.schema().fields() != self.schema.fields() {
            return Err(ShardError::Schema {
                path: self.dir.clone(),
                reason: format!(
                    "batch schema {} does not match shard schema {}",
                    crate::schema::canonical_schema(&batch.schema()),
                    crate::schema::canonical_schema(&self.schema)
                ),
            });
        }
        let batch = if batch.schema().metadata() != self.schema.metadata() {
            RecordBatch::try_new(self.schema.clone(), batch.columns().to_vec()).map_err(|e| {
                ShardError::Arrow {
                    path: self.dir.clone(),
                    source: e,
                }
            })?
        } else {
            batch.clone()
        };
        let mut offset = 0usize;
        let total = batch.num_rows();
        while offset < total {
            if self.current.is_none() {
                self.open_next()?;
            }
            let open = self.current.as_mut().expect("opened above");
            // Write at most up to the next row-group boundary so the byte
            // limit is checked at deterministic points.
            let to_shard_end = (self.limits.max_rows - open.rows) as usize;
            let rg = self.limits.row_group_rows;
            let to_rg_end = rg - (open.rows as usize % rg);
            let take = (total - offset).min(to_shard_end).min(to_rg_end);
            let slice = batch.slice(offset, take);
            open.writer
                .write(&slice)
                .map_err(|e| ShardError::parquet(&open.tmp, e))?;
            open.rows += take as u64;
            offset += take;
            let at_rg_boundary = (open.rows as usize).is_multiple_of(rg);
            if at_rg_boundary {
                open.writer
                    .flush()
                    .map_err(|e| ShardError::parquet(&open.tmp, e))?;
                crate::crash::point("shard.row_group");
            }
            let full_rows = open.rows >= self.limits.max_rows;
            let full_bytes =
                at_rg_boundary && open.writer.bytes_written() as u64 >= self.limits.max_bytes;
            if full_rows || full_bytes {
                self.close_current()?;
            }
        }
        Ok(())
    }

    /// Close the open shard and return every shard written, in order.
    pub fn finish(mut self) -> Result<Vec<WrittenShard>, ShardError> {
        self.close_current()?;
        Ok(std::mem::take(&mut self.written))
    }
}

impl Drop for ShardWriter {
    fn drop(&mut self) {
        // An abandoned writer leaves no half file behind under its final name;
        // remove the temporary so a failed unit leaves its folder clean.
        if let Some(open) = self.current.take() {
            let _ = std::fs::remove_file(&open.tmp);
        }
    }
}
