//! MCAP files (`.mcap`), standalone or as ROS 2 bag storage.
//!
//! The `mcap` crate parses records, decompresses chunks and checks their
//! CRCs; offsets, lengths and chunk order are handled here so that every
//! failure names its byte offset and no length read from the file is used
//! before it is checked against the file. The file is never read whole:
//! opening reads the footer and the summary section, and reading fetches one
//! chunk at a time at its offset, so memory is bounded by the largest chunk
//! (and the messages of chunks overlapping in time), not by the recording:
//! a recording of tens of GB reads like one of a few MB.
//! With a summary section the chunk indexes drive reading: chunks are
//! visited by start time and their messages merged, so chunks that overlap
//! in time still come out in log-time order without sorting every message.
//! Without a usable summary (a file cut short while recording, a corrupt
//! index) the buffer is walked linearly instead, with a warning, since that
//! is exactly the case where recovering what was recorded matters most.

use std::borrow::Cow;
use std::cmp::Reverse;
use std::collections::{BTreeMap, BTreeSet, BinaryHeap};
use std::path::{Path, PathBuf};

use mcap::records::{self, op, ChunkIndex, Record};

use super::rosbag2::{index_stream, RawStream};
use super::{BagFile, Connection, Encoding, Messages, RosError};

const MAGIC: &[u8] = b"\x89MCAP0\r\n";

/// A decompressed chunk may be at most this many times its compressed
/// size (plus 1 MiB): the bound on what a lying `uncompressed_size` can
/// make the reader allocate.
const MAX_RATIO: u64 = 1024;

/// One channel as the file describes it.
#[derive(Debug, Clone)]
pub(crate) struct Channel {
    pub id: u16,
    pub topic: String,
    pub message_encoding: String,
    pub schema_name: String,
    pub schema_encoding: String,
    pub schema_data: Vec<u8>,
    pub count: Option<u64>,
}

impl Channel {
    /// The connection this channel becomes (with `id` as its connection id).
    pub(crate) fn connection(&self, id: u32) -> Connection {
        let (encoding, definition) = match (
            self.message_encoding.as_str(),
            self.schema_encoding.as_str(),
        ) {
            ("cdr", "ros2msg") | ("ros1", "ros1msg") | ("cdr", "ros1msg") | ("ros1", "ros2msg") => {
                let enc = if self.message_encoding == "cdr" {
                    Encoding::Cdr
                } else {
                    Encoding::Ros1
                };
                (
                    enc,
                    Some(String::from_utf8_lossy(&self.schema_data).into_owned()),
                )
            }
            ("cdr", "") => (Encoding::Cdr, None),
            ("ros1", "") => (Encoding::Ros1, None),
            ("cdr", other) | ("ros1", other) => (
                Encoding::other(&format!("{} (schema {other})", self.message_encoding)),
                None,
            ),
            (other, _) => (Encoding::other(other), None),
        };
        Connection {
            id,
            topic: self.topic.clone(),
            msgtype: self.schema_name.clone(),
            definition,
            encoding,
            count: self.count,
        }
    }
}

/// Where a file's bytes come from: the file itself, read a range at a
/// time, or a buffer already in memory (a file-compressed ROS 2 bag).
enum Backing {
    File {
        file: std::fs::File,
        len: u64,
        /// Bytes read so far (what opening and reading cost, for tests and
        /// the debug log).
        fetched: std::sync::atomic::AtomicU64,
    },
    Memory(Vec<u8>),
}

impl Backing {
    /// Bytes read from the file so far (`None` for a buffer in memory).
    fn fetched(&self) -> Option<u64> {
        match self {
            Backing::File { fetched, .. } => {
                Some(fetched.load(std::sync::atomic::Ordering::Relaxed))
            }
            Backing::Memory(_) => None,
        }
    }

    fn len(&self) -> u64 {
        match self {
            Backing::File { len, .. } => *len,
            Backing::Memory(b) => b.len() as u64,
        }
    }

    /// `len` bytes at `offset`; a range past the end is an error, checked
    /// before anything is allocated.
    fn read_at(&self, offset: u64, len: u64) -> Result<Cow<'_, [u8]>, String> {
        let size = self.len();
        let r = span(offset, len, size as usize).ok_or_else(|| {
            format!("{len} bytes at byte {offset} run past the end of the file ({size} bytes)")
        })?;
        match self {
            Backing::Memory(b) => Ok(Cow::Borrowed(&b[r])),
            Backing::File { file, fetched, .. } => {
                let mut out = vec![0u8; r.len()];
                read_exact_at(file, &mut out, offset).map_err(|e| e.to_string())?;
                fetched.fetch_add(len, std::sync::atomic::Ordering::Relaxed);
                Ok(Cow::Owned(out))
            }
        }
    }

    /// The summary section, found from the footer (reads only its bytes).
    fn summary(&self) -> Result<Option<mcap::Summary>, String> {
        use mcap::sans_io::{SummaryReadEvent, SummaryReader, SummaryReaderOptions};
        let mut reader = SummaryReader::new_with_options(
            SummaryReaderOptions::default().with_file_size(self.len()),
        );
        let mut pos = 0u64;
        while let Some(event) = reader.next_event() {
            match event.map_err(|e| e.to_string())? {
                SummaryReadEvent::ReadRequest(n) => {
                    // Past the end a read is empty, as with a file: the
                    // reader then reports the file as cut short.
                    let n = (n as u64).min(self.len().saturating_sub(pos));
                    let bytes = if n == 0 {
                        Cow::Borrowed(&[][..])
                    } else {
                        self.read_at(pos, n)?
                    };
                    reader.insert(bytes.len()).copy_from_slice(&bytes);
                    reader.notify_read(bytes.len());
                    pos += n;
                }
                SummaryReadEvent::SeekRequest(to) => {
                    pos = match to {
                        std::io::SeekFrom::Start(p) => Some(p),
                        std::io::SeekFrom::End(d) => self.len().checked_add_signed(d),
                        std::io::SeekFrom::Current(d) => pos.checked_add_signed(d),
                    }
                    .ok_or("the footer points before the start of the file")?;
                    reader.notify_seeked(pos);
                }
            }
        }
        Ok(reader.finish())
    }

    /// One whole top-level `what` record (`chunk`, `metadata`, ...) at
    /// `offset` of `len` bytes (opcode and length included), as its index
    /// states, checked to be an `opcode` record of that length.
    fn record_at(
        &self,
        what: &str,
        offset: u64,
        len: u64,
        opcode: u8,
    ) -> Result<Cow<'_, [u8]>, String> {
        if span(offset, len, self.len() as usize).is_none() {
            return Err(format!("{what} runs past the end of the file"));
        }
        let rec = self.read_at(offset, len)?;
        if rec.len() < 9 || rec[0] != opcode {
            return Err(format!("{what} index does not point at a {what} record"));
        }
        let body = u64::from_le_bytes(rec[1..9].try_into().unwrap_or_default());
        if body != rec.len() as u64 - 9 {
            return Err(format!(
                "{what} record length {body} disagrees with the {what} index ({})",
                rec.len() - 9
            ));
        }
        Ok(rec)
    }
}

#[cfg(unix)]
fn read_exact_at(file: &std::fs::File, buf: &mut [u8], offset: u64) -> std::io::Result<()> {
    std::os::unix::fs::FileExt::read_exact_at(file, buf, offset)
}

#[cfg(windows)]
fn read_exact_at(file: &std::fs::File, mut buf: &mut [u8], mut offset: u64) -> std::io::Result<()> {
    use std::os::windows::fs::FileExt;
    while !buf.is_empty() {
        match file.seek_read(buf, offset)? {
            0 => return Err(std::io::ErrorKind::UnexpectedEof.into()),
            n => {
                buf = &mut buf[n..];
                offset += n as u64;
            }
        }
    }
    Ok(())
}

/// An opened MCAP file: its channels, metadata and a way to stream its
/// messages. Shared by [`McapBag`] and the ROS 2 bag reader.
pub(crate) struct McapFile {
    path: PathBuf,
    data: Backing,
    /// Chunk indexes from the summary; `None` reads linearly.
    chunks: Option<Vec<ChunkIndex>>,
    pub channels: BTreeMap<u16, Channel>,
    pub metadata: BTreeMap<String, String>,
}

fn container(path: &Path, offset: u64, reason: impl Into<String>) -> RosError {
    RosError::container(path, offset, reason)
}

/// `[offset, offset + len)` inside a buffer of `size` bytes, as a range.
fn span(offset: u64, len: u64, size: usize) -> Option<std::ops::Range<usize>> {
    let end = offset.checked_add(len)?;
    if end > size as u64 {
        return None;
    }
    Some(offset as usize..end as usize)
}

impl McapFile {
    pub(crate) fn open(path: &Path) -> Result<McapFile, RosError> {
        let file = std::fs::File::open(path).map_err(|e| RosError::io(path, e))?;
        let len = file.metadata().map_err(|e| RosError::io(path, e))?.len();
        let fetched = Default::default();
        Self::from_backing(path, Backing::File { file, len, fetched })
    }

    pub(crate) fn from_bytes(path: &Path, buf: Vec<u8>) -> Result<McapFile, RosError> {
        Self::from_backing(path, Backing::Memory(buf))
    }

    fn from_backing(path: &Path, data: Backing) -> Result<McapFile, RosError> {
        let magic = data.read_at(0, MAGIC.len() as u64);
        if magic.as_deref().ok() != Some(MAGIC) {
            return Err(container(path, 0, "not an MCAP file (bad magic)"));
        }
        let mut f = McapFile {
            path: path.to_path_buf(),
            data,
            chunks: None,
            channels: BTreeMap::new(),
            metadata: BTreeMap::new(),
        };
        match f.read_summary() {
            Ok(true) => return Ok(f),
            Ok(false) => {}
            Err(reason) => {
                tracing::warn!(
                    "{}: summary section unusable ({reason}); reading the file linearly",
                    path.display()
                );
                f.channels.clear();
                f.metadata.clear();
            }
        }
        f.chunks = None;
        f.scan()?;
        Ok(f)
    }

    /// Loads channels, metadata and chunk indexes from the summary.
    /// `Ok(false)`: there is no summary (or it does not index the chunks).
    fn read_summary(&mut self) -> Result<bool, String> {
        let Some(summary) = self.data.summary()? else {
            return Ok(false);
        };
        let counts = summary
            .stats
            .as_ref()
            .map(|s| s.channel_message_counts.clone());
        let message_count = summary.stats.as_ref().map(|s| s.message_count);
        if summary.chunk_indexes.is_empty() && message_count != Some(0) {
            // Unchunked or unindexed messages: only a linear read finds them.
            return Ok(false);
        }
        for c in summary.chunk_indexes.iter() {
            let at = c.chunk_start_offset;
            if span(at, c.chunk_length, self.data.len() as usize).is_none() {
                return Err(format!("chunk index at byte {at} points past the end"));
            }
            if self.data.read_at(at, 1)?[0] != op::CHUNK {
                return Err(format!(
                    "chunk index points at byte {at} which is not a chunk"
                ));
            }
        }
        for (id, ch) in &summary.channels {
            let (name, enc, data) = match &ch.schema {
                Some(s) => (s.name.clone(), s.encoding.clone(), s.data.to_vec()),
                None => (String::new(), String::new(), Vec::new()),
            };
            self.channels.insert(
                *id,
                Channel {
                    id: *id,
                    topic: ch.topic.clone(),
                    message_encoding: ch.message_encoding.clone(),
                    schema_name: name,
                    schema_encoding: enc,
                    schema_data: data,
                    count: counts.as_ref().map(|m| m.get(id).copied().unwrap_or(0)),
                },
            );
        }
        for m in &summary.metadata_indexes {
            let rec = self
                .data
                .record_at("metadata", m.offset, m.length, op::METADATA)?;
            match mcap::parse_record(op::METADATA, &rec[9..]) {
                Ok(Record::Metadata(rec)) => {
                    for (k, v) in rec.metadata {
                        self.metadata.insert(format!("{}.{k}", rec.name), v);
                    }
                }
                Ok(_) => return Err(format!("byte {} is not a metadata record", m.offset)),
                Err(e) => return Err(format!("metadata record at byte {}: {e}", m.offset)),
            }
        }
        for a in &summary.attachment_indexes {
            let rec = self
                .data
                .record_at("attachment", a.offset, a.length, op::ATTACHMENT)?;
            match mcap::parse_record(op::ATTACHMENT, &rec[9..]) {
                Ok(Record::Attachment { header, data, .. }) => {
                    self.metadata.insert(
                        format!("attachment.{}", header.name),
                        attachment_summary(&data),
                    );
                }
                Ok(_) => return Err(format!("byte {} is not an attachment", a.offset)),
                Err(e) => return Err(format!("attachment at byte {}: {e}", a.offset)),
            }
        }
        self.chunks = Some(summary.chunk_indexes);
        Ok(true)
    }

    /// Reads every record from the start, collecting schemas, channels,
    /// metadata and attachments, and checking that every message's channel
    /// is known.
    fn scan(&mut self) -> Result<(), RosError> {
        let mut schemas: BTreeMap<u16, (String, String, Vec<u8>)> = BTreeMap::new();
        let mut channels: BTreeMap<u16, records::Channel> = BTreeMap::new();
        let mut metadata = BTreeMap::new();
        let path = self.path.clone();
        let res = walk(&path, &self.data, &mut |offset, rec| {
            match rec {
                Record::Schema { header, data } => {
                    schemas.insert(header.id, (header.name, header.encoding, data.to_vec()));
                }
                Record::Channel(c) => {
                    channels.insert(c.id, c);
                }
                Record::Metadata(m) => {
                    for (k, v) in m.metadata {
                        metadata.insert(format!("{}.{k}", m.name), v);
                    }
                }
                Record::Attachment { header, data, .. } => {
                    metadata.insert(
                        format!("attachment.{}", header.name),
                        attachment_summary(&data),
                    );
                }
                Record::Message { header, .. } if !channels.contains_key(&header.channel_id) => {
                    return Err(container(
                        &path,
                        offset,
                        format!("message on unknown channel {}", header.channel_id),
                    ));
                }
                _ => {}
            }
            Ok(())
        });
        res?;
        self.channels = channels
            .into_values()
            .map(|c| {
                let (name, enc, data) = schemas.get(&c.schema_id).cloned().unwrap_or_default();
                (
                    c.id,
                    Channel {
                        id: c.id,
                        topic: c.topic,
                        message_encoding: c.message_encoding,
                        schema_name: name,
                        schema_encoding: enc,
                        schema_data: data,
                        // Not known without a summary's statistics.
                        count: None,
                    },
                )
            })
            .collect();
        self.metadata = metadata;
        Ok(())
    }

    pub(crate) fn path(&self) -> &Path {
        &self.path
    }

    /// Messages of the channels in `filter` (all if empty) in log-time
    /// order (ties in file order), as `(channel, log_time, data)`.
    /// Messages on `filter`'s channels (all if empty) in log-time order,
    /// those on `bare` channels without their bytes.
    pub(crate) fn stream(
        &self,
        filter: &BTreeSet<u16>,
        bare: &BTreeSet<u16>,
    ) -> Result<RawStream<'_, u16>, RosError> {
        match &self.chunks {
            Some(chunks) => {
                let mut order: Vec<&ChunkIndex> = chunks
                    .iter()
                    .filter(|c| {
                        filter.is_empty()
                            || c.message_index_offsets.is_empty()
                            || c.message_index_offsets.keys().any(|k| filter.contains(k))
                    })
                    .collect();
                order.sort_by_key(|c| (c.message_start_time, c.chunk_start_offset));
                Ok(Box::new(Indexed {
                    file: self,
                    order,
                    next: 0,
                    heap: BinaryHeap::new(),
                    filter: filter.clone(),
                    bare: bare.clone(),
                    failed: false,
                }))
            }
            None => {
                // Linear fallback: collect, then order by log time (stable).
                let mut msgs: Vec<(u64, u16, Vec<u8>)> = Vec::new();
                walk(&self.path, &self.data, &mut |offset, rec| {
                    if let Record::Message { header, data } = rec {
                        if !self.channels.contains_key(&header.channel_id) {
                            return Err(container(
                                &self.path,
                                offset,
                                format!("message on unknown channel {}", header.channel_id),
                            ));
                        }
                        if filter.is_empty() || filter.contains(&header.channel_id) {
                            let data = payload(data, bare.contains(&header.channel_id));
                            msgs.push((header.log_time, header.channel_id, data));
                        }
                    }
                    Ok(())
                })?;
                msgs.sort_by_key(|m| m.0);
                Ok(Box::new(msgs.into_iter().map(|(t, c, d)| Ok((c, t, d)))))
            }
        }
    }

    /// Decompresses one chunk and returns its messages on `filter`'s
    /// channels, with their position in the chunk.
    fn load_chunk(
        &self,
        c: &ChunkIndex,
        filter: &BTreeSet<u16>,
        bare: &BTreeSet<u16>,
    ) -> Result<Vec<(u64, u16, Vec<u8>)>, RosError> {
        let off = c.chunk_start_offset;
        let rec = self
            .data
            .record_at("chunk", off, c.chunk_length, op::CHUNK)
            .map_err(|reason| container(&self.path, off, reason))?;
        let (header, data) = match mcap::parse_record(op::CHUNK, &rec[9..]) {
            Ok(Record::Chunk { header, data }) => (header, data),
            Ok(_) => return Err(container(&self.path, off, "not a chunk record")),
            Err(e) => return Err(container(&self.path, off, format!("chunk: {e}"))),
        };
        if header.compressed_size != c.compressed_size
            || header.uncompressed_size != c.uncompressed_size
        {
            return Err(container(
                &self.path,
                off,
                format!(
                    "chunk sizes (compressed {}, uncompressed {}) disagree with the chunk index ({}, {})",
                    header.compressed_size,
                    header.uncompressed_size,
                    c.compressed_size,
                    c.uncompressed_size
                ),
            ));
        }
        let mut out = Vec::new();
        chunk_records(&self.path, off, header, &data, &mut |rec| {
            if let Record::Message { header, data } = rec {
                if !self.channels.contains_key(&header.channel_id) {
                    return Err(format!("message on unknown channel {}", header.channel_id));
                }
                if filter.is_empty() || filter.contains(&header.channel_id) {
                    let data = payload(data, bare.contains(&header.channel_id));
                    out.push((header.log_time, header.channel_id, data));
                }
            }
            Ok(())
        })?;
        Ok(out)
    }
}

/// A message's bytes, or none for a bare channel's.
fn payload(data: Cow<'_, [u8]>, bare: bool) -> Vec<u8> {
    if bare {
        Vec::new()
    } else {
        data.into_owned()
    }
}

/// `<bytes> xxh3:<hex>` for an attachment.
fn attachment_summary(data: &[u8]) -> String {
    format!(
        "{} xxh3:{:016x}",
        data.len(),
        xxhash_rust::xxh3::xxh3_64(data)
    )
}

/// The records inside one chunk, decompressed, CRC-checked. Decompression
/// and the walk over the chunk's records are done here so that both are
/// bounded by the chunk header (itself bounded by the compressed size).
fn chunk_records(
    path: &Path,
    offset: u64,
    header: records::ChunkHeader,
    data: &[u8],
    f: &mut dyn FnMut(Record<'_>) -> Result<(), String>,
) -> Result<(), RosError> {
    let err = |reason: String| container(path, offset, format!("chunk: {reason}"));
    let limit = header
        .compressed_size
        .saturating_mul(MAX_RATIO)
        .saturating_add(1 << 20)
        .min(u32::MAX as u64);
    let size = header.uncompressed_size;
    if size > limit {
        return Err(err(format!(
            "claims {size} uncompressed bytes from {} compressed",
            header.compressed_size
        )));
    }
    let owned;
    let plain: &[u8] = match header.compression.as_str() {
        "" => data,
        "zstd" => {
            let dec =
                zstd::stream::read::Decoder::new(data).map_err(|e| err(format!("zstd: {e}")))?;
            owned = read_bounded(dec, size).map_err(|e| err(format!("zstd: {e}")))?;
            &owned
        }
        "lz4" => {
            let dec = lz4::Decoder::new(data).map_err(|e| err(format!("lz4: {e}")))?;
            owned = read_bounded(dec, size).map_err(|e| err(format!("lz4: {e}")))?;
            &owned
        }
        other => return Err(err(format!("compression {other:?} is not supported"))),
    };
    if plain.len() as u64 != size {
        return Err(err(format!(
            "decompresses to {} bytes, header says {size}",
            plain.len()
        )));
    }
    if header.uncompressed_crc != 0 {
        let crc = crc32fast::hash(plain);
        if crc != header.uncompressed_crc {
            return Err(err(format!(
                "CRC mismatch (recorded {:08x}, computed {crc:08x})",
                header.uncompressed_crc
            )));
        }
    }
    let mut pos = 0usize;
    while pos < plain.len() {
        if plain.len() - pos < 9 {
            return Err(err(format!("record header cut off at chunk byte {pos}")));
        }
        let opcode = plain[pos];
        let len = u64::from_le_bytes(plain[pos + 1..pos + 9].try_into().unwrap_or_default());
        let body = span(pos as u64 + 9, len, plain.len()).ok_or_else(|| {
            err(format!(
                "record (opcode {opcode:#04x}) of {len} bytes at chunk byte {pos} runs past the chunk"
            ))
        })?;
        let body = &plain[body];
        let rec = mcap::parse_record(opcode, body)
            .map_err(|e| err(format!("record {opcode:#04x} at chunk byte {pos}: {e}")))?;
        f(rec).map_err(err)?;
        pos += 9 + body.len();
    }
    Ok(())
}

/// Reads exactly what `r` yields, failing past `limit` bytes.
fn read_bounded(r: impl std::io::Read, limit: u64) -> Result<Vec<u8>, String> {
    use std::io::Read;
    let mut out = Vec::with_capacity(limit.min(64 << 20) as usize);
    r.take(limit.saturating_add(1))
        .read_to_end(&mut out)
        .map_err(|e| e.to_string())?;
    if out.len() as u64 > limit {
        return Err(format!(
            "decompresses to more than the {limit} bytes the header states"
        ));
    }
    Ok(out)
}

/// Walks the top-level records after the magic, with their offsets,
/// descending into chunks, up to the footer. Reads one record at a time.
fn walk(
    path: &Path,
    data: &Backing,
    f: &mut dyn FnMut(u64, Record<'_>) -> Result<(), RosError>,
) -> Result<(), RosError> {
    let size = data.len();
    let mut pos = MAGIC.len() as u64;
    loop {
        if pos == size {
            return Err(container(
                path,
                pos,
                "file ends without a footer (truncated?)",
            ));
        }
        if size - pos < 9 {
            return Err(container(
                path,
                pos,
                format!("record header cut off ({} bytes left)", size - pos),
            ));
        }
        let head = data.read_at(pos, 9).map_err(|e| container(path, pos, e))?;
        let opcode = head[0];
        let len = u64::from_le_bytes(head[1..9].try_into().unwrap_or_default());
        if span(pos + 9, len, size as usize).is_none() {
            return Err(container(
                path,
                pos,
                format!(
                    "record (opcode {opcode:#04x}) of {len} bytes runs past the end of the file ({size} bytes)"
                ),
            ));
        }
        let body = data
            .read_at(pos + 9, len)
            .map_err(|e| container(path, pos, e))?;
        let rec = mcap::parse_record(opcode, &body)
            .map_err(|e| container(path, pos, format!("record {opcode:#04x}: {e}")))?;
        match rec {
            Record::Footer(_) => return Ok(()),
            Record::Chunk { header, data } => {
                let data: Cow<'_, [u8]> = data;
                chunk_records(path, pos, header, &data, &mut |r| {
                    f(pos, r).map_err(|e| e.to_string())
                })?;
            }
            other => f(pos, other)?,
        }
        pos += 9 + len;
    }
}

/// Chunk-index-driven reading in log-time order.
struct Indexed<'a> {
    file: &'a McapFile,
    order: Vec<&'a ChunkIndex>,
    next: usize,
    /// (log_time, chunk offset, position in chunk) -> message.
    #[allow(clippy::type_complexity)]
    heap: BinaryHeap<Reverse<(u64, u64, usize, u16, Vec<u8>)>>,
    filter: BTreeSet<u16>,
    bare: BTreeSet<u16>,
    failed: bool,
}

impl Iterator for Indexed<'_> {
    type Item = Result<(u16, u64, Vec<u8>), RosError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        while self.next < self.order.len() {
            let c = self.order[self.next];
            let load = match self.heap.peek() {
                None => true,
                Some(Reverse((t, ..))) => c.message_start_time <= *t,
            };
            if !load {
                break;
            }
            self.next += 1;
            match self.file.load_chunk(c, &self.filter, &self.bare) {
                Ok(msgs) => {
                    for (i, (t, ch, d)) in msgs.into_iter().enumerate() {
                        self.heap.push(Reverse((t, c.chunk_start_offset, i, ch, d)));
                    }
                }
                Err(e) => {
                    self.failed = true;
                    return Some(Err(e));
                }
            }
        }
        let next = self.heap.pop();
        if next.is_none() {
            if let Some(read) = self.file.data.fetched() {
                tracing::debug!(
                    "{}: {read} of {} bytes read",
                    self.file.path.display(),
                    self.file.data.len()
                );
            }
        }
        next.map(|Reverse((t, _, _, ch, d))| Ok((ch, t, d)))
    }
}

/// A standalone `.mcap` file.
pub struct McapBag {
    file: McapFile,
    connections: Vec<Connection>,
}

impl McapBag {
    pub fn open(path: &Path) -> Result<McapBag, RosError> {
        let file = McapFile::open(path)?;
        Ok(Self::from_file(file))
    }

    fn from_file(file: McapFile) -> McapBag {
        let connections = file
            .channels
            .values()
            .map(|c| c.connection(c.id as u32))
            .collect();
        McapBag { file, connections }
    }
}

impl BagFile for McapBag {
    fn path(&self) -> &Path {
        self.file.path()
    }
    fn format(&self) -> &'static str {
        "mcap"
    }
    fn connections(&self) -> &[Connection] {
        &self.connections
    }
    fn metadata(&self) -> &BTreeMap<String, String> {
        &self.file.metadata
    }
    fn files(&self) -> Vec<PathBuf> {
        vec![self.file.path().to_path_buf()]
    }
    fn messages(&self, conns: &[u32]) -> Result<Messages<'_>, RosError> {
        self.messages_bare(conns, &[])
    }
    fn messages_bare(&self, conns: &[u32], bare: &[u32]) -> Result<Messages<'_>, RosError> {
        let channels = |ids: &[u32]| -> Result<BTreeSet<u16>, RosError> {
            ids.iter()
                .map(|&c| {
                    u16::try_from(c)
                        .ok()
                        .filter(|id| self.file.channels.contains_key(id))
                        .ok_or_else(|| {
                            RosError::unsupported(self.path(), format!("no connection with id {c}"))
                        })
                })
                .collect()
        };
        let (filter, bare) = (channels(conns)?, channels(bare)?);
        let stream = self.file.stream(&filter, &bare)?;
        Ok(index_stream(Box::new(
            stream.map(|r| r.map(|(c, t, d)| (c as u32, t, d))),
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    /// An MCAP written by the `mcap` crate: two channels, `n` messages,
    /// zstd chunks of about `chunk` bytes.
    pub(crate) fn write_mcap(
        n: u32,
        chunk: u64,
        compression: Option<mcap::Compression>,
    ) -> Vec<u8> {
        let mut out = std::io::Cursor::new(Vec::new());
        {
            let mut w = mcap::WriteOptions::new()
                .compression(compression)
                .chunk_size(Some(chunk))
                .profile("ros2")
                .create(&mut out)
                .unwrap();
            let schema = Arc::new(mcap::Schema {
                id: 1,
                name: "std_msgs/msg/String".into(),
                encoding: "ros2msg".into(),
                data: Cow::Borrowed(b"string data"),
            });
            let chans: Vec<Arc<mcap::Channel>> = ["/a", "/b"]
                .iter()
                .enumerate()
                .map(|(i, t)| {
                    Arc::new(mcap::Channel {
                        id: i as u16,
                        topic: t.to_string(),
                        schema: Some(schema.clone()),
                        message_encoding: "cdr".into(),
                        metadata: Default::default(),
                    })
                })
                .collect();
            for i in 0..n {
                let s = format!("hello {i}");
                let mut data = vec![0, 1, 0, 0];
                data.extend((s.len() as u32 + 1).to_le_bytes());
                data.extend(s.as_bytes());
                data.push(0);
                w.write(&mcap::Message {
                    channel: chans[(i % 2) as usize].clone(),
                    sequence: i,
                    // Out of order within the file on purpose.
                    log_time: 1000 + ((i * 7919) % n) as u64,
                    publish_time: 0,
                    data: Cow::Owned(data),
                })
                .unwrap();
            }
            w.write_metadata(&mcap::records::Metadata {
                name: "robot".into(),
                metadata: [("name".to_string(), "wx200".to_string())].into(),
            })
            .unwrap();
            w.attach(&mcap::Attachment {
                log_time: 0,
                create_time: 0,
                name: "calib.yaml".into(),
                media_type: "text/yaml".into(),
                data: Cow::Borrowed(b"k: 1\n"),
            })
            .unwrap();
            w.finish().unwrap();
        }
        out.into_inner()
    }

    fn open_bytes(b: Vec<u8>) -> Result<McapBag, RosError> {
        McapFile::from_bytes(Path::new("t.mcap"), b).map(McapBag::from_file)
    }

    fn all(b: &McapBag) -> Result<Vec<super::super::RawMessage>, RosError> {
        b.messages(&[])?.collect()
    }

    #[test]
    fn indexed_and_linear_agree_in_log_time_order() {
        let bytes = write_mcap(200, 300, Some(mcap::Compression::Zstd));
        let bag = open_bytes(bytes.clone()).unwrap();
        assert!(bag.file.chunks.as_ref().is_some_and(|c| c.len() > 3));
        assert_eq!(bag.metadata()["robot.name"], "wx200");
        let att = &bag.metadata()["attachment.calib.yaml"];
        assert!(att.starts_with("5 xxh3:"), "{att}");
        let msgs = all(&bag).unwrap();
        assert_eq!(msgs.len(), 200);
        assert!(msgs.windows(2).all(|w| w[0].log_time <= w[1].log_time));
        assert_eq!(bag.connections()[0].count, Some(100));
        assert_eq!(bag.connections()[0].encoding, Encoding::Cdr);
        let mut lin = open_bytes(bytes).unwrap();
        lin.file.chunks = None;
        assert_eq!(all(&lin).unwrap(), msgs);
        // Per-channel indices count up from zero.
        let b: Vec<u64> = msgs
            .iter()
            .filter(|m| m.conn == 1)
            .map(|m| m.index)
            .collect();
        assert_eq!(b, (0..100).collect::<Vec<_>>());
        // Filtering keeps only the chosen channel.
        let only_a: Vec<_> = bag
            .messages(&[0])
            .unwrap()
            .collect::<Result<_, _>>()
            .unwrap();
        assert_eq!(only_a.len(), 100);
        assert!(bag.messages(&[9]).is_err());
    }

    #[test]
    fn a_file_on_disk_is_read_by_its_index_a_chunk_at_a_time() {
        let bytes = write_mcap(4000, 4096, Some(mcap::Compression::Zstd));
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.mcap");
        std::fs::write(&path, &bytes).unwrap();
        let disk = McapBag::open(&path).unwrap();
        let opened = disk.file.data.fetched().unwrap();
        let chunks = disk.file.chunks.as_ref().map_or(0, Vec::len);
        assert!(chunks > 10, "{chunks} chunks");
        // Opening reads the footer, the summary and one byte per chunk.
        assert!(
            opened < bytes.len() as u64 / 4,
            "opening read {opened} of {} bytes",
            bytes.len()
        );
        let msgs = all(&disk).unwrap();
        assert_eq!(msgs, all(&open_bytes(bytes.clone()).unwrap()).unwrap());
        assert_eq!(msgs.len(), 4000);
        // Every chunk once, nothing more.
        let read = disk.file.data.fetched().unwrap() - opened;
        let chunk_bytes: u64 = disk
            .file
            .chunks
            .iter()
            .flatten()
            .map(|c| c.chunk_length)
            .sum();
        assert_eq!(read, chunk_bytes);
        assert_eq!(disk.metadata()["robot.name"], "wx200");
        // Cut short on disk: read linearly, record by record, as in memory.
        std::fs::write(&path, &bytes[..bytes.len() - 1]).unwrap();
        let cut = McapBag::open(&path).unwrap();
        assert!(cut.file.chunks.is_none());
        assert_eq!(all(&cut).unwrap(), msgs);
    }

    /// Offset of the first chunk record.
    fn first_chunk(b: &[u8]) -> usize {
        let mut pos = 8;
        loop {
            if b[pos] == op::CHUNK {
                return pos;
            }
            let len = u64::from_le_bytes(b[pos + 1..pos + 9].try_into().unwrap()) as usize;
            pos += 9 + len;
        }
    }

    #[test]
    fn lying_crc_and_sizes_are_container_errors_with_offsets() {
        let bytes = write_mcap(50, 10_000, None);
        let at = first_chunk(&bytes);
        // Chunk body: start(8) end(8) uncompressed_size(8) crc(4) ...
        let mut crc = bytes.clone();
        crc[at + 9 + 24] ^= 0xff;
        let bag = open_bytes(crc).unwrap();
        let e = all(&bag).unwrap_err();
        match &e {
            RosError::Container { offset, reason, .. } => {
                assert_eq!(*offset, at as u64);
                assert!(reason.contains("CRC"), "{reason}");
            }
            other => panic!("{other:?}"),
        }
        // compressed_size comes after the compression string (u32 len + "").
        let mut size = bytes.clone();
        let cs = at + 9 + 28 + 4;
        size[cs] = size[cs].wrapping_add(1);
        let e = all(&open_bytes(size).unwrap()).unwrap_err();
        assert!(
            matches!(&e, RosError::Container { offset, .. } if *offset == at as u64),
            "{e:?}"
        );
        // A record length larger than the file, linearly read.
        let mut long = bytes.clone();
        long[at + 1..at + 9].copy_from_slice(&(u64::MAX / 2).to_le_bytes());
        let e = open_bytes(long)
            .map(|b| all(&b))
            .and_then(|r| r)
            .unwrap_err();
        assert!(e.to_string().contains("t.mcap"), "{e}");
        assert!(matches!(e, RosError::Container { .. }), "{e:?}");
    }

    #[test]
    fn truncations_and_bit_flips_never_panic() {
        let bytes = write_mcap(40, 400, Some(mcap::Compression::Lz4));
        // Only the closing magic missing: the summary is unusable, but the
        // linear read still finds every message before the footer.
        let lost_magic = open_bytes(bytes[..bytes.len() - 1].to_vec()).unwrap();
        assert!(lost_magic.file.chunks.is_none());
        assert_eq!(all(&lost_magic).unwrap().len(), 40);
        for cut in [
            0,
            4,
            8,
            20,
            bytes.len() / 3,
            bytes.len() / 2,
            bytes.len() - 30,
        ] {
            let r = open_bytes(bytes[..cut].to_vec()).and_then(|b| all(&b).map(|_| ()));
            let e = r.expect_err(&format!("cut {cut} of {}", bytes.len()));
            assert!(matches!(e, RosError::Container { .. }), "cut {cut}: {e:?}");
        }
        let mut state = 0x9e3779b97f4a7c15u64;
        for _ in 0..400 {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            let mut b = bytes.clone();
            let i = (state as usize) % b.len();
            b[i] ^= 1 << (state >> 60 & 7);
            let cut = if state & 1 == 0 {
                b.len()
            } else {
                (state as usize >> 3) % b.len()
            };
            b.truncate(cut);
            if let Ok(bag) = open_bytes(b) {
                let _ = all(&bag);
            }
        }
    }

    #[test]
    fn unknown_encodings_open_but_are_listed_as_other() {
        let ch = Channel {
            id: 3,
            topic: "/j".into(),
            message_encoding: "json".into(),
            schema_name: "x".into(),
            schema_encoding: "jsonschema".into(),
            schema_data: vec![],
            count: None,
        };
        assert_eq!(ch.connection(3).encoding, Encoding::Other("json"));
        let idl = Channel {
            message_encoding: "cdr".into(),
            schema_encoding: "ros2idl".into(),
            ..ch
        };
        assert_eq!(
            idl.connection(3).encoding,
            Encoding::Other("cdr (schema ros2idl)")
        );
    }
}
