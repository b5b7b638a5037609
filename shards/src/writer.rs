//! The shard writer: record batches in, bounded, checksummed Parquet files out.
//!
//! Shard boundaries depend only on the rows written and the limits, never on
//! timing or thread count, so the same input always yields the same files.
//! Each file is written under `*.tmp`, fsynced and renamed when closed; its
//! checksum is computed while writing, so publishing costs no second read.
//!
//! Encoding and compressing a row group is most of the cost of writing, and
//! row groups are independent: complete row groups are queued and encoded on
//! all cores, then appended in order. The bytes are those of a sequential
//! `ArrowWriter` (the same column writers fed the same slices), and shard
//! boundaries are still decided row group by row group in order, so neither
//! depends on the thread count.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use arrow_array::RecordBatch;
use arrow_schema::DataType;
use arrow_schema::SchemaRef;
use parquet::arrow::arrow_writer::{compute_leaves, ArrowColumnChunk, ArrowRowGroupWriterFactory};
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::file::writer::SerializedFileWriter;
use parquet::schema::types::ColumnPath;
use rayon::prelude::*;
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

type Sink = HashingWriter<BufWriter<File>>;

struct OpenShard {
    writer: SerializedFileWriter<Sink>,
    name: String,
    tmp: PathBuf,
    rows: u64,
}

/// Complete row groups waiting to be encoded, and the one being filled:
/// each row group is the slices `write` was given, in order.
#[derive(Default)]
struct Queue {
    ready: Vec<Vec<RecordBatch>>,
    ready_rows: u64,
    filling: Vec<RecordBatch>,
    filling_rows: usize,
}

/// Writes shards named `<prefix>-<part:04>.parquet` into one directory.
pub struct ShardWriter {
    dir: PathBuf,
    prefix: String,
    schema: SchemaRef,
    limits: ShardLimits,
    props: WriterProperties,
    current: Option<OpenShard>,
    /// Column writers for every shard (one schema; no per-file state).
    columns: Option<ArrowRowGroupWriterFactory>,
    queue: Queue,
    /// Row groups encoded at once: the thread count, or 1 when a shard's
    /// row limit is not a whole number of row groups (then a shard may end
    /// mid row group and the next one's groups start from its first row).
    batch: usize,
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
        let props = writer_properties(&limits, &schema)?;
        let batch = if limits.max_rows.is_multiple_of(limits.row_group_rows as u64) {
            rayon::current_num_threads().max(1)
        } else {
            1
        };
        Ok(ShardWriter {
            dir: dir.to_path_buf(),
            prefix: prefix.to_string(),
            schema,
            limits,
            batch,
            props,
            current: None,
            columns: None,
            queue: Queue::default(),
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
        let (writer, columns) =
            ArrowWriter::try_new(sink, self.schema.clone(), Some(self.props.clone()))
                .and_then(ArrowWriter::into_serialized_writer)
                .map_err(|e| ShardError::parquet(&tmp, e))?;
        self.columns.get_or_insert(columns);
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
        let rg = self.limits.row_group_rows;
        while offset < total {
            // Rows already bound for the open shard (appended, queued, or in
            // the row group being filled): a row group never crosses its
            // row limit.
            let q = &self.queue;
            let shard_rows = self.current.as_ref().map_or(0, |o| o.rows) + q.ready_rows;
            let to_shard_end = (self.limits.max_rows - shard_rows) as usize - q.filling_rows;
            let take = (total - offset).min(rg - q.filling_rows).min(to_shard_end);
            self.queue.filling.push(batch.slice(offset, take));
            self.queue.filling_rows += take;
            offset += take;
            if self.queue.filling_rows == rg || take == to_shard_end {
                self.seal_row_group();
                // A row group that ends the shard is appended now, so the
                // next one is planned against the next shard.
                if self.queue.ready.len() >= self.batch || take == to_shard_end {
                    self.flush_ready()?;
                }
            }
        }
        Ok(())
    }

    /// Moves the row group being filled to the queue of complete ones.
    fn seal_row_group(&mut self) {
        let q = &mut self.queue;
        if q.filling_rows == 0 {
            return;
        }
        q.ready_rows += q.filling_rows as u64;
        q.ready.push(std::mem::take(&mut q.filling));
        q.filling_rows = 0;
    }

    /// Encodes the queued row groups in parallel, then appends them in
    /// order, closing a shard after the row group that fills it (by rows,
    /// or by bytes at a row-group boundary) and opening the next.
    fn flush_ready(&mut self) -> Result<(), ShardError> {
        let groups = std::mem::take(&mut self.queue.ready);
        self.queue.ready_rows = 0;
        if groups.is_empty() {
            return Ok(());
        }
        if self.current.is_none() {
            self.open_next()?;
        }
        let columns = self
            .columns
            .as_ref()
            .expect("set when the first shard opened");
        let schema = &self.schema;
        let encoded: Vec<_> = groups
            .par_iter()
            .map(|g| encode_row_group(columns, schema, g))
            .collect();
        for (group, chunks) in groups.iter().zip(encoded) {
            if self.current.is_none() {
                self.open_next()?;
            }
            let open = self.current.as_mut().expect("opened above");
            let chunks = chunks.map_err(|e| ShardError::parquet(&open.tmp, e))?;
            append_row_group(&mut open.writer, chunks)
                .map_err(|e| ShardError::parquet(&open.tmp, e))?;
            open.rows += group.iter().map(|b| b.num_rows() as u64).sum::<u64>();
            crate::crash::point("shard.row_group");
            let full_rows = open.rows >= self.limits.max_rows;
            let at_rg_boundary = (open.rows as usize).is_multiple_of(self.limits.row_group_rows);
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
        self.seal_row_group();
        self.flush_ready()?;
        self.close_current()?;
        Ok(std::mem::take(&mut self.written))
    }
}

/// The Parquet settings every shard is written with.
fn writer_properties(
    limits: &ShardLimits,
    schema: &SchemaRef,
) -> Result<WriterProperties, ShardError> {
    let level =
        ZstdLevel::try_new(limits.zstd_level).map_err(|e| ShardError::Invalid(e.to_string()))?;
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
    Ok(builder.build())
}

/// One row group's column chunks: every slice through the same column
/// writers `ArrowWriter` would use, in order.
fn encode_row_group(
    columns: &ArrowRowGroupWriterFactory,
    schema: &SchemaRef,
    slices: &[RecordBatch],
) -> parquet::errors::Result<Vec<ArrowColumnChunk>> {
    let mut writers = columns.create_column_writers(0)?;
    for b in slices {
        let mut next = writers.iter_mut();
        for (field, column) in schema.fields().iter().zip(b.columns()) {
            for leaf in compute_leaves(field, column)? {
                let w = next.next().ok_or_else(|| {
                    parquet::errors::ParquetError::General("more leaves than column writers".into())
                })?;
                w.write(&leaf)?;
            }
        }
    }
    writers.into_iter().map(|w| w.close()).collect()
}

fn append_row_group(
    file: &mut SerializedFileWriter<Sink>,
    chunks: Vec<ArrowColumnChunk>,
) -> parquet::errors::Result<()> {
    let mut group = file.next_row_group()?;
    for c in chunks {
        c.append_to_row_group(&mut group)?;
    }
    group.close()?;
    Ok(())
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

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use arrow_array::builder::{FixedSizeListBuilder, Float32Builder};
    use arrow_array::{ArrayRef, Int64Array, StringArray};
    use arrow_schema::{Field, Schema};

    use super::*;

    fn schema() -> SchemaRef {
        let item = Arc::new(Field::new("item", DataType::Float32, false));
        Arc::new(Schema::new(vec![
            Field::new("i", DataType::Int64, false),
            Field::new("s", DataType::Utf8, false),
            Field::new("v", DataType::FixedSizeList(item, 24), false),
        ]))
    }

    /// Rows `[from, from + n)`: numbers that compress like robot data.
    fn batch(from: usize, n: usize) -> RecordBatch {
        let mut v = FixedSizeListBuilder::new(Float32Builder::new(), 24)
            .with_field(Arc::new(Field::new("item", DataType::Float32, false)));
        for r in from..from + n {
            for d in 0..24 {
                v.values()
                    .append_value(((r * 7 + d * 13) % 101) as f32 * 0.01 + (r as f32).sin());
            }
            v.append(true);
        }
        let cols: Vec<ArrayRef> = vec![
            Arc::new(Int64Array::from_iter_values(
                (from..from + n).map(|r| r as i64),
            )),
            Arc::new(StringArray::from_iter_values(
                (from..from + n).map(|r| format!("episode {}", r / 700)),
            )),
            Arc::new(v.finish()),
        ];
        RecordBatch::try_new(schema(), cols).unwrap()
    }

    /// Input batches of uneven sizes, none aligned to a row group.
    fn inputs() -> Vec<RecordBatch> {
        let mut out = Vec::new();
        let mut at = 0;
        for n in [300, 1500, 7, 2048, 1, 999, 4100, 333, 2600] {
            out.push(batch(at, n));
            at += n;
        }
        out
    }

    /// The oracle: parquet's own sequential `ArrowWriter`, given each
    /// batch cut at row-group and shard boundaries, flushed at every
    /// row-group boundary, a new file at `max_rows` or, at a row-group
    /// boundary, `max_bytes`.
    fn reference(limits: &ShardLimits) -> Vec<Vec<u8>> {
        let props = writer_properties(limits, &schema()).unwrap();
        let new = || ArrowWriter::try_new(Vec::new(), schema(), Some(props.clone())).unwrap();
        let (mut files, mut w, mut rows) = (Vec::new(), new(), 0u64);
        let rg = limits.row_group_rows;
        for b in inputs() {
            let mut off = 0;
            while off < b.num_rows() {
                let take = (b.num_rows() - off)
                    .min((limits.max_rows - rows) as usize)
                    .min(rg - rows as usize % rg);
                w.write(&b.slice(off, take)).unwrap();
                rows += take as u64;
                off += take;
                let boundary = (rows as usize).is_multiple_of(rg);
                if boundary {
                    w.flush().unwrap();
                }
                if rows >= limits.max_rows
                    || boundary && w.bytes_written() as u64 >= limits.max_bytes
                {
                    files.push(std::mem::replace(&mut w, new()).into_inner().unwrap());
                    rows = 0;
                }
            }
        }
        if rows > 0 {
            files.push(w.into_inner().unwrap());
        }
        files
    }

    fn written(limits: &ShardLimits, threads: usize) -> Vec<Vec<u8>> {
        let dir = tempfile::tempdir().unwrap();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        let shards = pool.install(|| {
            let mut w = ShardWriter::new(dir.path(), "t", schema(), limits.clone()).unwrap();
            for b in inputs() {
                w.write(&b).unwrap();
            }
            w.finish().unwrap()
        });
        shards
            .iter()
            .map(|s| std::fs::read(dir.path().join(&s.file)).unwrap())
            .collect()
    }

    #[test]
    fn files_are_the_bytes_of_a_sequential_arrow_writer_for_any_thread_count() {
        let base = ShardLimits {
            row_group_rows: 1024,
            ..Default::default()
        };
        let cases = [
            ("one shard", base.clone()),
            (
                "row-limited shards",
                ShardLimits {
                    max_rows: 4096,
                    ..base.clone()
                },
            ),
            (
                "shards ending mid row group",
                ShardLimits {
                    max_rows: 3000,
                    ..base.clone()
                },
            ),
            (
                "byte-limited shards",
                ShardLimits {
                    max_bytes: 40_000,
                    ..base.clone()
                },
            ),
        ];
        for (what, limits) in cases {
            let want = reference(&limits);
            assert_eq!(
                want.len() == 1,
                what == "one shard",
                "{what}: {} files",
                want.len()
            );
            for threads in [1, 3] {
                let got = written(&limits, threads);
                assert_eq!(
                    got.len(),
                    want.len(),
                    "{what}, {threads} threads: file count"
                );
                for (k, (g, w)) in got.iter().zip(&want).enumerate() {
                    assert!(g == w, "{what}, {threads} threads: file {k} differs");
                }
            }
        }
    }
}
