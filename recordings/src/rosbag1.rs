//! ROS 1 bags (format v2.0), read natively.
//!
//! A v2.0 bag is a flat run of records (`header_len`, `name=value` header
//! fields, `data_len`, data): a bag header pointing at the index, chunks of
//! (optionally lz4/bz2 compressed) connection and message records, per-chunk
//! index records, and at `index_pos` the connection and chunk-info records.
//! The index lets a bag be listed (connections, counts, time ranges) without
//! touching the chunks, so it is used whenever it reads cleanly. A bag that
//! was never closed (recorder killed) has no index, and a truncated one has
//! a dangling `index_pos`; for those the reader scans the records from the
//! start and keeps every chunk that reads whole, saying so in a warning, so
//! what was recorded up to the damage is still usable.
//!
//! Chunks are not in time order in general (the recorder may flush them out
//! of order), so messages are merged: chunks ordered by start time are
//! decompressed only once the merge reaches their start, and released when
//! drained, so memory holds the chunks whose time ranges overlap, not the
//! bag. Ties are broken by file position (chunk offset, then offset in the
//! chunk), which is the order the recorder wrote them.
//!
//! ROS 1 chunks carry no checksum: corruption inside a compressed chunk is
//! caught by the decompressor or by the decompressed size not matching the
//! chunk header's `size`; corruption in an uncompressed chunk shows only as
//! records that do not parse or messages that do not decode.

use std::cmp::Reverse;
use std::collections::{BTreeMap, BinaryHeap, HashMap, HashSet, VecDeque};
use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use super::{BagFile, Connection, Encoding, Messages, RawMessage, RosError};

const MAGIC: &[u8] = b"#ROSBAG V2.0\n";
/// Largest decompressed chunk accepted. The recorder's chunks are about
/// 768 KiB; a chunk holds at least one message, so this is the largest
/// single message the reader can return.
pub const MAX_CHUNK_SIZE: u64 = 1 << 30;

const OP_MSG_DATA: u8 = 0x02;
const OP_BAG_HEADER: u8 = 0x03;
const OP_INDEX_DATA: u8 = 0x04;
const OP_CHUNK: u8 = 0x05;
const OP_CHUNK_INFO: u8 = 0x06;
const OP_CONNECTION: u8 = 0x07;

/// A record's header fields, in file order.
struct Header {
    fields: Vec<(Vec<u8>, Vec<u8>)>,
}

impl Header {
    fn parse(bytes: &[u8]) -> Result<Header, String> {
        let mut fields = Vec::new();
        let mut rest = bytes;
        while !rest.is_empty() {
            let (len, tail) = split_u32(rest).ok_or("header field length cut off")?;
            let field = tail
                .get(..len as usize)
                .ok_or_else(|| format!("header field of {len} bytes runs past its header"))?;
            rest = tail.get(len as usize..).unwrap_or_default();
            let eq = field
                .iter()
                .position(|&b| b == b'=')
                .ok_or("header field without `=`")?;
            let (name, value) = field.split_at(eq);
            fields.push((name.to_vec(), value.get(1..).unwrap_or_default().to_vec()));
        }
        Ok(Header { fields })
    }

    fn get(&self, name: &str) -> Option<&[u8]> {
        self.fields
            .iter()
            .find(|(n, _)| n == name.as_bytes())
            .map(|(_, v)| v.as_slice())
    }

    fn req(&self, name: &str) -> Result<&[u8], String> {
        self.get(name)
            .ok_or_else(|| format!("record header has no `{name}` field"))
    }

    fn op(&self) -> Result<u8, String> {
        match self.req("op")? {
            [op] => Ok(*op),
            v => Err(format!("`op` field of {} bytes (expected 1)", v.len())),
        }
    }

    fn u32(&self, name: &str) -> Result<u32, String> {
        let v = self.req(name)?;
        let a: [u8; 4] = v
            .try_into()
            .map_err(|_| format!("`{name}` field of {} bytes (expected 4)", v.len()))?;
        Ok(u32::from_le_bytes(a))
    }

    fn u64(&self, name: &str) -> Result<u64, String> {
        let v = self.req(name)?;
        let a: [u8; 8] = v
            .try_into()
            .map_err(|_| format!("`{name}` field of {} bytes (expected 8)", v.len()))?;
        Ok(u64::from_le_bytes(a))
    }

    /// A ROS `time` field (`sec`, `nsec` as two u32) as nanoseconds.
    fn time(&self, name: &str) -> Result<u64, String> {
        let v = self.u64(name)?;
        Ok((v & 0xffff_ffff) * 1_000_000_000 + (v >> 32))
    }

    fn string(&self, name: &str) -> Result<String, String> {
        Ok(String::from_utf8_lossy(self.req(name)?).into_owned())
    }
}

fn split_u32(b: &[u8]) -> Option<(u32, &[u8])> {
    let head: [u8; 4] = b.get(..4)?.try_into().ok()?;
    Some((u32::from_le_bytes(head), b.get(4..)?))
}

/// A record parsed from an in-memory buffer (a chunk's contents).
struct SliceRecord<'a> {
    header: Header,
    data: &'a [u8],
    next: usize,
}

fn record_in(buf: &[u8], pos: usize) -> Result<SliceRecord<'_>, String> {
    let rest = buf.get(pos..).ok_or("record starts past the end")?;
    let (hlen, rest) = split_u32(rest).ok_or("record header length cut off")?;
    let hbytes = rest
        .get(..hlen as usize)
        .ok_or_else(|| format!("record header of {hlen} bytes runs past the end"))?;
    let header = Header::parse(hbytes)?;
    let rest = rest.get(hlen as usize..).unwrap_or_default();
    let (dlen, rest) = split_u32(rest).ok_or("record data length cut off")?;
    let data = rest
        .get(..dlen as usize)
        .ok_or_else(|| format!("record data of {dlen} bytes runs past the end"))?;
    let next = pos + 8 + hlen as usize + dlen as usize;
    Ok(SliceRecord { header, data, next })
}

/// A record header read from the file; its data stays on disk.
struct FileRecord {
    header: Header,
    data_pos: u64,
    data_len: u32,
    next: u64,
}

/// Reads the bag file with every length checked against its size.
struct BagReader {
    file: File,
    len: u64,
}

impl BagReader {
    fn open(path: &Path) -> Result<BagReader, RosError> {
        let file = File::open(path).map_err(|e| RosError::io(path, e))?;
        let len = file.metadata().map_err(|e| RosError::io(path, e))?.len();
        Ok(BagReader { file, len })
    }

    /// `len` bytes at `pos`, which the caller has checked lie in the file.
    fn read_at(&mut self, pos: u64, len: u64) -> Result<Vec<u8>, String> {
        if pos.checked_add(len).is_none_or(|end| end > self.len) {
            return Err(format!(
                "{len} bytes at byte {pos} run past the end of the file ({} bytes)",
                self.len
            ));
        }
        let mut buf = vec![0u8; len as usize];
        self.file
            .seek(SeekFrom::Start(pos))
            .and_then(|_| self.file.read_exact(&mut buf))
            .map_err(|e| format!("reading {len} bytes at byte {pos}: {e}"))?;
        Ok(buf)
    }

    fn u32_at(&mut self, pos: u64) -> Result<u32, String> {
        let b = self.read_at(pos, 4)?;
        Ok(split_u32(&b).map_or(0, |(v, _)| v))
    }

    fn record_at(&mut self, pos: u64) -> Result<FileRecord, String> {
        let hlen = self.u32_at(pos)? as u64;
        if pos + 4 + hlen + 4 > self.len {
            return Err(format!(
                "record header of {hlen} bytes runs past the end of the file ({} bytes)",
                self.len
            ));
        }
        let header = Header::parse(&self.read_at(pos + 4, hlen)?)?;
        let data_len = self.u32_at(pos + 4 + hlen)?;
        let data_pos = pos + 8 + hlen;
        let next = data_pos + data_len as u64;
        if next > self.len {
            return Err(format!(
                "record data of {data_len} bytes runs past the end of the file ({} bytes)",
                self.len
            ));
        }
        Ok(FileRecord {
            header,
            data_pos,
            data_len,
            next,
        })
    }

    fn data(&mut self, rec: &FileRecord) -> Result<Vec<u8>, String> {
        self.read_at(rec.data_pos, rec.data_len as u64)
    }

    /// The chunk record at `pos`, decompressed.
    fn chunk_at(&mut self, pos: u64) -> Result<Vec<u8>, String> {
        let rec = self.record_at(pos)?;
        if rec.header.op()? != OP_CHUNK {
            return Err(format!(
                "expected a chunk record (op 0x05), found op {:#04x}",
                rec.header.op()?
            ));
        }
        let compression = rec.header.string("compression")?;
        let size = rec.header.u32("size")? as u64;
        if size > MAX_CHUNK_SIZE {
            return Err(format!(
                "chunk of {size} bytes decompressed exceeds the limit of {MAX_CHUNK_SIZE}"
            ));
        }
        let raw = self.data(&rec)?;
        decompress(&compression, &raw, size)
    }
}

/// Decompresses a chunk's data to exactly `size` bytes.
fn decompress(compression: &str, raw: &[u8], size: u64) -> Result<Vec<u8>, String> {
    let out = match compression {
        "none" => raw.to_vec(),
        "lz4" | "bz2" => {
            // Reading one byte past `size` detects a chunk that decompresses
            // to more than its header says without unbounded growth.
            let mut out = Vec::with_capacity(size as usize);
            let res = if compression == "lz4" {
                lz4_flex::frame::FrameDecoder::new(raw)
                    .take(size + 1)
                    .read_to_end(&mut out)
            } else {
                bzip2::read::BzDecoder::new(raw)
                    .take(size + 1)
                    .read_to_end(&mut out)
            };
            res.map_err(|e| format!("{compression} chunk does not decompress: {e}"))?;
            out
        }
        other => return Err(format!("unsupported chunk compression `{other}`")),
    };
    if out.len() as u64 != size {
        return Err(format!(
            "{compression} chunk holds {}{} bytes, its header says {size}",
            out.len(),
            if out.len() as u64 > size { "+" } else { "" }
        ));
    }
    Ok(out)
}

/// Where a chunk is and what it holds, from the index or from a scan.
#[derive(Debug, Clone)]
struct ChunkRef {
    /// Offset of the chunk record in the file.
    pos: u64,
    start_time: u64,
    /// Message count per connection id.
    counts: Vec<(u32, u32)>,
}

/// An opened ROS 1 bag.
pub struct Ros1Bag {
    path: PathBuf,
    connections: Vec<Connection>,
    metadata: BTreeMap<String, String>,
    chunks: Vec<ChunkRef>,
    indexed: bool,
    warnings: Vec<String>,
}

fn connection_from(id: u32, header: &Header, data: &[u8]) -> Result<Connection, String> {
    let fields = Header::parse(data).map_err(|e| format!("connection {id}: {e}"))?;
    let topic = match header.get("topic") {
        Some(t) => String::from_utf8_lossy(t).into_owned(),
        None => fields.string("topic")?,
    };
    Ok(Connection {
        id,
        topic,
        msgtype: fields.string("type")?,
        definition: fields
            .get("message_definition")
            .map(|d| String::from_utf8_lossy(d).into_owned()),
        encoding: Encoding::Ros1,
        count: None,
    })
}

impl Ros1Bag {
    /// Opens a bag, listing it from its index or, when the index is missing
    /// or unreadable, from a scan of the records.
    pub fn open(path: impl AsRef<Path>) -> Result<Ros1Bag, RosError> {
        let path = path.as_ref().to_path_buf();
        let mut r = BagReader::open(&path)?;
        let cerr = |offset: u64, reason: String| RosError::container(&path, offset, reason);
        let magic_len = MAGIC.len() as u64;
        let magic = r.read_at(0, magic_len.min(r.len)).map_err(|e| cerr(0, e))?;
        if magic != MAGIC {
            if magic.starts_with(b"#ROSBAG V") {
                let line = String::from_utf8_lossy(&magic);
                return Err(RosError::unsupported(
                    &path,
                    format!(
                        "ROS bag version `{}` (only V2.0 is read)",
                        line.trim().trim_start_matches("#ROSBAG ")
                    ),
                ));
            }
            return Err(cerr(0, "not a ROS 1 bag (no `#ROSBAG V2.0` magic)".into()));
        }
        let head = r.record_at(magic_len).map_err(|e| cerr(magic_len, e))?;
        let op = head.header.op().map_err(|e| cerr(magic_len, e))?;
        if op != OP_BAG_HEADER {
            return Err(cerr(
                magic_len,
                format!("expected the bag header record (op 0x03), found op {op:#04x}"),
            ));
        }
        let index_pos = head
            .header
            .u64("index_pos")
            .map_err(|e| cerr(magic_len, e))?;
        let conn_count = head
            .header
            .u32("conn_count")
            .map_err(|e| cerr(magic_len, e))?;
        let chunk_count = head
            .header
            .u32("chunk_count")
            .map_err(|e| cerr(magic_len, e))?;
        let mut bag = Ros1Bag {
            path: path.clone(),
            connections: Vec::new(),
            metadata: BTreeMap::new(),
            chunks: Vec::new(),
            indexed: false,
            warnings: Vec::new(),
        };
        let index = if index_pos < head.next || index_pos > r.len {
            Err(format!(
                "index position {index_pos} is not inside the file ({} bytes): \
                 the bag was not closed or is truncated",
                r.len
            ))
        } else {
            read_index(&mut r, index_pos, conn_count, chunk_count)
        };
        match index {
            Ok((conns, chunks)) => {
                bag.connections = conns;
                bag.chunks = chunks;
                bag.indexed = true;
            }
            Err(reason) => {
                bag.warn(format!(
                    "no usable index ({reason}); reading the bag by scanning its records"
                ));
                bag.scan(&mut r, head.next);
            }
        }
        let mut counts: HashMap<u32, u64> = HashMap::new();
        for c in &bag.chunks {
            for &(conn, n) in &c.counts {
                *counts.entry(conn).or_default() += n as u64;
            }
        }
        for c in &mut bag.connections {
            c.count = Some(counts.get(&c.id).copied().unwrap_or(0));
        }
        bag.connections.sort_by_key(|c| c.id);
        Ok(bag)
    }

    /// Whether the bag was listed from its index (false: from a scan).
    pub fn is_indexed(&self) -> bool {
        self.indexed
    }

    /// What was wrong with the bag but did not stop it from being read
    /// (also logged as warnings).
    pub fn warnings(&self) -> &[String] {
        &self.warnings
    }

    fn warn(&mut self, msg: String) {
        tracing::warn!("{}: {msg}", self.path.display());
        self.warnings.push(msg);
    }

    /// Lists connections and chunks by reading every record from `pos`,
    /// stopping at the first one that does not read whole.
    fn scan(&mut self, r: &mut BagReader, mut pos: u64) {
        let mut conns: BTreeMap<u32, Connection> = BTreeMap::new();
        let mut loose_messages = 0u64;
        while pos < r.len {
            let step = (|| -> Result<u64, String> {
                let rec = r.record_at(pos)?;
                match rec.header.op()? {
                    OP_CONNECTION => {
                        let id = rec.header.u32("conn")?;
                        let data = r.data(&rec)?;
                        if let std::collections::btree_map::Entry::Vacant(e) = conns.entry(id) {
                            e.insert(connection_from(id, &rec.header, &data)?);
                        }
                    }
                    OP_CHUNK => {
                        let chunk = r.chunk_at(pos)?;
                        let summary = summarize_chunk(&chunk, pos, &mut conns)?;
                        if let Some(c) = summary {
                            self.chunks.push(c);
                        }
                    }
                    OP_MSG_DATA => loose_messages += 1,
                    // The index records are what the scan replaces.
                    OP_INDEX_DATA | OP_CHUNK_INFO | OP_BAG_HEADER => {}
                    _ => {}
                }
                Ok(rec.next)
            })();
            match step {
                Ok(next) => pos = next,
                Err(reason) => {
                    self.warn(format!(
                        "stopped reading at byte {pos} of {}: {reason}; \
                         keeping the {} chunks before it",
                        r.len,
                        self.chunks.len()
                    ));
                    break;
                }
            }
        }
        if loose_messages > 0 {
            self.warn(format!(
                "{loose_messages} message records outside chunks were skipped"
            ));
        }
        self.connections = conns.into_values().collect();
    }
}

/// Reads the connection and chunk-info records at `index_pos`.
fn read_index(
    r: &mut BagReader,
    index_pos: u64,
    conn_count: u32,
    chunk_count: u32,
) -> Result<(Vec<Connection>, Vec<ChunkRef>), String> {
    let mut pos = index_pos;
    let mut conns: Vec<Connection> = Vec::new();
    let mut chunks = Vec::new();
    let mut seen = HashSet::new();
    while conns.len() < conn_count as usize || chunks.len() < chunk_count as usize {
        let at = |e: String| format!("index record at byte {pos}: {e}");
        let rec = r.record_at(pos).map_err(at)?;
        match rec.header.op().map_err(at)? {
            OP_CONNECTION => {
                let id = rec.header.u32("conn").map_err(at)?;
                let data = r.data(&rec).map_err(at)?;
                if seen.insert(id) {
                    conns.push(connection_from(id, &rec.header, &data).map_err(at)?);
                }
            }
            OP_CHUNK_INFO => {
                let ver = rec.header.u32("ver").map_err(at)?;
                if ver != 1 {
                    return Err(at(format!("chunk info version {ver} (expected 1)")));
                }
                let chunk_pos = rec.header.u64("chunk_pos").map_err(at)?;
                if chunk_pos >= index_pos {
                    return Err(at(format!("chunk position {chunk_pos} is past the index")));
                }
                let start_time = rec.header.time("start_time").map_err(at)?;
                let count = rec.header.u32("count").map_err(at)?;
                let data = r.data(&rec).map_err(at)?;
                if data.len() as u64 != count as u64 * 8 {
                    return Err(at(format!(
                        "chunk info lists {count} connections in {} bytes",
                        data.len()
                    )));
                }
                let counts = data
                    .chunks_exact(8)
                    .map(|e| {
                        let (conn, rest) = split_u32(e).unwrap_or_default();
                        let (n, _) = split_u32(rest).unwrap_or_default();
                        (conn, n)
                    })
                    .collect();
                chunks.push(ChunkRef {
                    pos: chunk_pos,
                    start_time,
                    counts,
                });
            }
            other => return Err(at(format!("unexpected op {other:#04x} in the index"))),
        }
        pos = rec.next;
    }
    for c in &chunks {
        if let Some((conn, _)) = c.counts.iter().find(|(id, _)| !seen.contains(id)) {
            return Err(format!(
                "chunk at byte {} lists connection {conn}, which the index does not define",
                c.pos
            ));
        }
    }
    Ok((conns, chunks))
}

/// One message of an opened chunk.
struct Entry {
    time: u64,
    /// Offset of the message record in the decompressed chunk.
    offset: usize,
    conn: u32,
    data: std::ops::Range<usize>,
}

/// The message records of a decompressed chunk, optionally only those of
/// `keep`, in (time, offset) order; connection records found along the way
/// go to `conns`.
fn chunk_entries(
    chunk: &[u8],
    keep: Option<&HashSet<u32>>,
    mut conns: Option<&mut BTreeMap<u32, Connection>>,
) -> Result<Vec<Entry>, String> {
    let mut entries = Vec::new();
    let mut pos = 0usize;
    while pos < chunk.len() {
        let at = |e: String| format!("record at byte {pos} of the decompressed chunk: {e}");
        let rec = record_in(chunk, pos).map_err(at)?;
        match rec.header.op().map_err(at)? {
            OP_MSG_DATA => {
                let conn = rec.header.u32("conn").map_err(at)?;
                let time = rec.header.time("time").map_err(at)?;
                if keep.is_none_or(|k| k.contains(&conn)) {
                    let start = rec.next - rec.data.len();
                    entries.push(Entry {
                        time,
                        offset: pos,
                        conn,
                        data: start..rec.next,
                    });
                }
            }
            OP_CONNECTION => {
                if let Some(conns) = conns.as_deref_mut() {
                    let id = rec.header.u32("conn").map_err(at)?;
                    if let std::collections::btree_map::Entry::Vacant(e) = conns.entry(id) {
                        e.insert(connection_from(id, &rec.header, rec.data).map_err(at)?);
                    }
                }
            }
            _ => {}
        }
        pos = rec.next;
    }
    entries.sort_by_key(|e| (e.time, e.offset));
    Ok(entries)
}

fn summarize_chunk(
    chunk: &[u8],
    pos: u64,
    conns: &mut BTreeMap<u32, Connection>,
) -> Result<Option<ChunkRef>, String> {
    let entries =
        chunk_entries(chunk, None, Some(conns)).map_err(|e| format!("chunk at byte {pos}: {e}"))?;
    let Some(first) = entries.first() else {
        return Ok(None);
    };
    let mut counts: BTreeMap<u32, u32> = BTreeMap::new();
    for e in &entries {
        if !conns.contains_key(&e.conn) {
            return Err(format!(
                "chunk at byte {pos}: message of connection {}, which the bag does not define",
                e.conn
            ));
        }
        *counts.entry(e.conn).or_default() += 1;
    }
    Ok(Some(ChunkRef {
        pos,
        start_time: first.time,
        counts: counts.into_iter().collect(),
    }))
}

struct OpenChunk {
    pos: u64,
    data: Vec<u8>,
    entries: Vec<Entry>,
    next: usize,
}

/// The k-way merge over chunks in time order.
struct MessageIter<'a> {
    bag: &'a Ros1Bag,
    reader: BagReader,
    keep: HashSet<u32>,
    /// Connections whose messages are yielded without their bytes.
    bare: HashSet<u32>,
    pending: VecDeque<&'a ChunkRef>,
    open: HashMap<usize, OpenChunk>,
    next_slot: usize,
    /// Head of each open chunk: (time, chunk offset, record offset, slot).
    heads: BinaryHeap<Reverse<(u64, u64, usize, usize)>>,
    counters: HashMap<u32, u64>,
    done: bool,
}

impl MessageIter<'_> {
    fn open_next_chunk(&mut self) -> Result<(), RosError> {
        let Some(c) = self.pending.pop_front() else {
            return Ok(());
        };
        let err = |reason: String| RosError::container(&self.bag.path, c.pos, reason);
        let data = self.reader.chunk_at(c.pos).map_err(err)?;
        let entries = chunk_entries(&data, Some(&self.keep), None).map_err(err)?;
        if entries.is_empty() {
            return Ok(());
        }
        let slot = self.next_slot;
        self.next_slot += 1;
        if let Some(first) = entries.first() {
            self.heads
                .push(Reverse((first.time, c.pos, first.offset, slot)));
        }
        self.open.insert(
            slot,
            OpenChunk {
                pos: c.pos,
                data,
                entries,
                next: 0,
            },
        );
        Ok(())
    }

    fn step(&mut self) -> Result<Option<RawMessage>, RosError> {
        // Open every chunk that could hold the next message: those starting
        // no later than the earliest head.
        while let Some(c) = self.pending.front() {
            match self.heads.peek() {
                Some(Reverse((t, ..))) if c.start_time > *t => break,
                _ => self.open_next_chunk()?,
            }
        }
        let Some(Reverse((_, _, _, slot))) = self.heads.pop() else {
            return Ok(None);
        };
        let Some(chunk) = self.open.get_mut(&slot) else {
            return Ok(None);
        };
        let Some(e) = chunk.entries.get(chunk.next) else {
            return Ok(None);
        };
        let (conn, time) = (e.conn, e.time);
        let msg_data = match self.bare.contains(&conn) {
            true => Vec::new(),
            false => chunk.data.get(e.data.clone()).unwrap_or_default().to_vec(),
        };
        chunk.next += 1;
        match chunk.entries.get(chunk.next) {
            Some(n) => self
                .heads
                .push(Reverse((n.time, chunk.pos, n.offset, slot))),
            None => {
                self.open.remove(&slot);
            }
        }
        let counter = self.counters.entry(conn).or_default();
        let index = *counter;
        *counter += 1;
        Ok(Some(RawMessage {
            conn,
            log_time: time,
            index,
            data: msg_data,
        }))
    }
}

impl Iterator for MessageIter<'_> {
    type Item = Result<RawMessage, RosError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        match self.step() {
            Ok(Some(m)) => Some(Ok(m)),
            Ok(None) => {
                self.done = true;
                None
            }
            Err(e) => {
                self.done = true;
                Some(Err(e))
            }
        }
    }
}

impl BagFile for Ros1Bag {
    fn path(&self) -> &Path {
        &self.path
    }

    fn format(&self) -> &'static str {
        "ros1"
    }

    fn connections(&self) -> &[Connection] {
        &self.connections
    }

    fn metadata(&self) -> &BTreeMap<String, String> {
        &self.metadata
    }

    fn files(&self) -> Vec<PathBuf> {
        vec![self.path.clone()]
    }

    fn messages(&self, conns: &[u32]) -> Result<Messages<'_>, RosError> {
        self.messages_bare(conns, &[])
    }
    fn messages_bare(&self, conns: &[u32], bare: &[u32]) -> Result<Messages<'_>, RosError> {
        let known: HashSet<u32> = self.connections.iter().map(|c| c.id).collect();
        let keep: HashSet<u32> = if conns.is_empty() {
            known
        } else {
            conns
                .iter()
                .copied()
                .filter(|c| known.contains(c))
                .collect()
        };
        let mut pending: Vec<&ChunkRef> = self
            .chunks
            .iter()
            .filter(|c| c.counts.iter().any(|(id, n)| *n > 0 && keep.contains(id)))
            .collect();
        pending.sort_by_key(|c| (c.start_time, c.pos));
        Ok(Box::new(MessageIter {
            bag: self,
            reader: BagReader::open(&self.path)?,
            keep,
            bare: bare.iter().copied().collect(),
            pending: pending.into(),
            open: HashMap::new(),
            next_slot: 0,
            heads: BinaryHeap::new(),
            counters: HashMap::new(),
            done: false,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgdef;
    use crate::ros1ser::{self, Ros1Decoder};
    use crate::Decoder;

    fn bag_path(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../tests/data/bags/ros1")
            .join(name)
    }

    fn decoders(bag: &Ros1Bag) -> HashMap<u32, Ros1Decoder> {
        bag.connections()
            .iter()
            .map(|c| {
                let text = c.definition.as_deref().unwrap_or_default();
                let schema =
                    msgdef::parse(&c.msgtype, text).unwrap_or_else(|e| panic!("{}: {e}", c.topic));
                (c.id, Ros1Decoder::new(schema))
            })
            .collect()
    }

    /// (topic, log time, per-connection index, canonical JSON) of every message.
    fn decode_all(bag: &Ros1Bag) -> Vec<(String, u64, u64, String)> {
        let decs = decoders(bag);
        let topics: HashMap<u32, &str> = bag
            .connections()
            .iter()
            .map(|c| (c.id, c.topic.as_str()))
            .collect();
        bag.messages(&[])
            .unwrap()
            .map(|m| {
                let m = m.unwrap();
                let v = decs[&m.conn]
                    .decode(&m.data)
                    .unwrap_or_else(|e| panic!("{}: {e}", topics[&m.conn]));
                (
                    topics[&m.conn].to_string(),
                    m.log_time,
                    m.index,
                    v.to_canonical_json(),
                )
            })
            .collect()
    }

    /// A copy of a bundled bag, changed by `edit`, in a temp dir.
    fn edited(name: &str, edit: impl FnOnce(&mut Vec<u8>)) -> (tempfile::TempDir, PathBuf) {
        let dir = tempfile::tempdir().unwrap();
        let mut bytes = std::fs::read(bag_path(name)).unwrap();
        edit(&mut bytes);
        let p = dir.path().join(name);
        std::fs::write(&p, bytes).unwrap();
        (dir, p)
    }

    /// Offset of the value of header field `name=` in the first record
    /// header at or after `from`.
    fn field_value_pos(bytes: &[u8], from: usize, name: &str) -> usize {
        let pat = format!("{name}=");
        from + bytes[from..]
            .windows(pat.len())
            .position(|w| w == pat.as_bytes())
            .unwrap()
            + pat.len()
    }

    /// First error from reading and decoding every message.
    fn first_error(path: &Path) -> Option<RosError> {
        let bag = match Ros1Bag::open(path) {
            Ok(b) => b,
            Err(e) => return Some(e),
        };
        let mut decs = HashMap::new();
        for c in bag.connections() {
            match Decoder::new(c, path, None) {
                Ok(d) => decs.insert(c.id, d),
                Err(e) => return Some(e),
            };
        }
        for m in bag.messages(&[]).unwrap() {
            match m {
                Ok(m) => {
                    if let Err(e) = decs[&m.conn].decode(&m) {
                        return Some(e);
                    }
                }
                Err(e) => return Some(e),
            }
        }
        None
    }

    #[test]
    fn rosbagjs_variants_decode_to_identical_messages() {
        let mut seqs = Vec::new();
        for name in ["example.bag", "example-lz4.bag", "example-bz2.bag"] {
            let bag = Ros1Bag::open(bag_path(name)).unwrap();
            assert!(bag.is_indexed(), "{name}");
            assert!(bag.warnings().is_empty(), "{name}: {:?}", bag.warnings());
            assert_eq!(bag.format(), "ros1");
            let total: u64 = bag.connections().iter().filter_map(|c| c.count).sum();
            assert_eq!(total, 8647, "{name}");
            let msgs = decode_all(&bag);
            assert_eq!(msgs.len(), 8647, "{name}");
            assert!(
                msgs.windows(2).all(|w| w[0].1 <= w[1].1),
                "{name}: not in time order"
            );
            // Indices count up per connection (topics may have several).
            seqs.push(msgs);
        }
        let strip = |s: &[(String, u64, u64, String)]| -> Vec<(String, u64, String)> {
            s.iter()
                .map(|(t, time, _, j)| (t.clone(), *time, j.clone()))
                .collect()
        };
        assert_eq!(strip(&seqs[0]), strip(&seqs[1]), "uncompressed vs lz4");
        assert_eq!(strip(&seqs[0]), strip(&seqs[2]), "uncompressed vs bz2");
        let first_tf = seqs[0].iter().find(|m| m.0 == "/tf_static").unwrap();
        assert!(
            first_tf.3.contains(r#""child_frame_id":"carrot""#),
            "{}",
            first_tf.3
        );
        assert!(first_tf
            .3
            .contains(r#""stamp":{"sec":1396293887,"nanosec":807552910}"#));
    }

    #[test]
    fn unsorted_chunks_are_merged_in_time_order() {
        let bag = Ros1Bag::open(bag_path("example-unsorted-chunks.bag")).unwrap();
        // The file holds the chunks as 2 s, 3 s, 1 s.
        let starts: Vec<u64> = bag.chunks.iter().map(|c| c.start_time).collect();
        assert_eq!(starts, [2_000_000_000, 3_000_000_000, 1_000_000_000]);
        let msgs = decode_all(&bag);
        let times: Vec<u64> = msgs.iter().map(|m| m.1).collect();
        assert_eq!(times, [1_000_000_000, 2_000_000_000, 3_000_000_000]);
        let idx: Vec<u64> = msgs.iter().map(|m| m.2).collect();
        assert_eq!(idx, [0, 1, 2]);
        assert!(msgs
            .iter()
            .all(|m| m.0 == "foo" && m.3.starts_with(r#"{"data":"#)));
    }

    #[test]
    fn empty_bag_has_no_messages() {
        let bag = Ros1Bag::open(bag_path("no-messages.bag")).unwrap();
        assert!(bag.is_indexed());
        assert!(bag.warnings().is_empty());
        assert!(bag.connections().is_empty());
        assert_eq!(bag.messages(&[]).unwrap().count(), 0);
    }

    #[test]
    fn waist_diagnostics_joint_states() {
        let path = bag_path("waist_diagnostics.bag");
        let bag = Ros1Bag::open(&path).unwrap();
        let js = bag
            .connections()
            .iter()
            .find(|c| c.topic == "/wx200/joint_states")
            .unwrap();
        assert_eq!(js.msgtype, "sensor_msgs/JointState");
        assert_eq!(js.count, Some(10_598));
        let schema = msgdef::parse(&js.msgtype, js.definition.as_deref().unwrap()).unwrap();
        let dec = Ros1Decoder::new(schema.clone());
        assert!(dec.is_fast());
        let mut n = 0u64;
        let mut last_time = 0;
        for m in bag.messages(&[js.id]).unwrap() {
            let m = m.unwrap();
            assert_eq!((m.conn, m.index), (js.id, n));
            assert!(m.log_time >= last_time);
            last_time = m.log_time;
            let fast = dec.decode(&m.data).unwrap();
            let generic = ros1ser::decode(&schema, &m.data).unwrap();
            assert_eq!(fast, generic, "message {n}");
            let names = fast.path("name").and_then(Value::to_strings).unwrap();
            assert_eq!(names.len(), 8);
            assert_eq!(names[0], "waist");
            assert_eq!(
                fast.path("position")
                    .and_then(Value::to_f64_vec)
                    .unwrap()
                    .len(),
                8
            );
            assert!(
                fast.path("header.stamp")
                    .and_then(Value::as_stamp_ns)
                    .unwrap()
                    > 0
            );
            n += 1;
        }
        assert_eq!(n, 10_598);
    }

    use crate::Value;

    #[test]
    fn duck_dunk_custom_messages_decode() {
        let bag = Ros1Bag::open(bag_path("duck_dunk.bag")).unwrap();
        let msgs = decode_all(&bag);
        let group: Vec<&String> = msgs
            .iter()
            .filter(|m| m.0 == "/wx250/commands/joint_group")
            .map(|m| &m.3)
            .collect();
        let single = msgs
            .iter()
            .filter(|m| m.0 == "/wx250/commands/joint_single")
            .count();
        assert_eq!((group.len(), single), (1194, 1194));
        assert!(
            group[0].starts_with(r#"{"name":"arm","cmd":[-0.0076699"#),
            "{}",
            group[0]
        );
    }

    #[test]
    fn unindexed_bag_is_scanned_with_a_warning() {
        let full = decode_all(&Ros1Bag::open(bag_path("waist_diagnostics.bag")).unwrap());
        // A recorder that was killed leaves index_pos at 0.
        let (_d, p) = edited("waist_diagnostics.bag", |b| {
            let at = field_value_pos(b, 13, "index_pos");
            b[at..at + 8].fill(0);
        });
        let bag = Ros1Bag::open(&p).unwrap();
        assert!(!bag.is_indexed());
        assert!(
            bag.warnings()[0].contains("no usable index"),
            "{:?}",
            bag.warnings()
        );
        let js = bag
            .connections()
            .iter()
            .find(|c| c.topic == "/wx200/joint_states");
        assert_eq!(js.and_then(|c| c.count), Some(10_598));
        assert_eq!(decode_all(&bag), full);
    }

    #[test]
    fn truncated_bags_yield_what_is_readable() {
        let full = decode_all(&Ros1Bag::open(bag_path("waist_diagnostics.bag")).unwrap());
        let len = std::fs::metadata(bag_path("waist_diagnostics.bag"))
            .unwrap()
            .len() as usize;
        for cut in [5, 13, 200, 4200, len / 3, len / 2, len - 1] {
            let (_d, p) = edited("waist_diagnostics.bag", |b| b.truncate(cut));
            match Ros1Bag::open(&p) {
                Err(e) => {
                    assert!(cut < 4117, "cut {cut}: {e}");
                    let text = e.to_string();
                    assert!(text.contains(&p.display().to_string()), "{text}");
                }
                Ok(bag) => {
                    assert!(cut >= 4117, "cut {cut} opened");
                    assert!(!bag.is_indexed());
                    assert!(
                        bag.warnings().iter().any(|w| w.contains("stopped reading")),
                        "cut {cut}: {:?}",
                        bag.warnings()
                    );
                    let got = decode_all(&bag);
                    assert!(got.len() < full.len() || cut == len - 1);
                    if cut == len / 2 {
                        assert!(!got.is_empty());
                    }
                    // What is kept is exactly the messages of the whole chunks.
                    for m in &got {
                        assert!(full.contains(m), "cut {cut}: {m:?}");
                    }
                    if cut == len - 1 {
                        // Only the index was damaged.
                        assert_eq!(got, full);
                    }
                }
            }
        }
    }

    #[test]
    fn record_length_past_the_end_is_a_container_error() {
        let (_d, p) = edited("waist_diagnostics.bag", |b| {
            b[4117..4121].copy_from_slice(&0xffff_fff0u32.to_le_bytes());
        });
        let err = first_error(&p).unwrap();
        assert!(
            matches!(err, RosError::Container { offset: 4117, .. }),
            "{err}"
        );
        let text = err.to_string();
        assert!(text.contains(&p.display().to_string()) && text.contains("runs past the end"));
    }

    #[test]
    fn lying_chunk_size_is_an_error_naming_the_chunk() {
        for name in ["example-lz4.bag", "example-bz2.bag", "example.bag"] {
            for delta in [-1i64, 1] {
                let (_d, p) = edited(name, |b| {
                    let at = field_value_pos(b, 4117, "size");
                    let v = u32::from_le_bytes(b[at..at + 4].try_into().unwrap());
                    b[at..at + 4].copy_from_slice(&((v as i64 + delta) as u32).to_le_bytes());
                });
                let err = first_error(&p).unwrap();
                let text = err.to_string();
                assert!(
                    matches!(err, RosError::Container { offset: 4117, .. })
                        && text.contains("its header says"),
                    "{name} {delta}: {text}"
                );
            }
        }
    }

    #[test]
    fn corrupt_compressed_payload_is_an_error() {
        for name in ["example-lz4.bag", "example-bz2.bag"] {
            let (_d, p) = edited(name, |b| {
                let start = field_value_pos(b, 4117, "size") + 200;
                for x in &mut b[start..start + 64] {
                    *x ^= 0x5a;
                }
            });
            let err = first_error(&p).unwrap_or_else(|| panic!("{name}: no error"));
            let text = err.to_string();
            assert!(text.contains(&p.display().to_string()), "{text}");
            assert!(
                matches!(err, RosError::Container { offset: 4117, .. }),
                "{name}: {text}"
            );
        }
    }

    #[test]
    fn bad_definition_and_short_message_name_topic_and_index() {
        let path = bag_path("waist_diagnostics.bag");
        let bag = Ros1Bag::open(&path).unwrap();
        let mut conn = bag.connections()[0].clone();
        assert_eq!(conn.topic, "/wx200/joint_states");
        let def = conn.definition.clone().unwrap();
        conn.definition = Some(def.replace("float64[] position", "float64[ position"));
        let err = Decoder::new(&conn, &path, None).err().unwrap();
        let text = err.to_string();
        assert!(matches!(err, RosError::Definition { .. }), "{text}");
        assert!(text.contains("/wx200/joint_states") && text.contains("waist_diagnostics.bag"));
        // One more field than the messages carry.
        conn.definition = Some(def.replace("float64[] effort", "float64[] effort\nfloat64 extra"));
        let dec = Decoder::new(&conn, &path, None).unwrap();
        let m = bag.messages(&[conn.id]).unwrap().nth(3).unwrap().unwrap();
        let err = dec.decode(&m).unwrap_err();
        let text = err.to_string();
        assert!(matches!(err, RosError::Message { index: 3, .. }), "{text}");
        assert!(
            text.contains("waist_diagnostics.bag")
                && text.contains("/wx200/joint_states")
                && text.contains("message 3")
                && text.contains("schema needs at least")
                && text.contains("`extra`"),
            "{text}"
        );
    }

    #[test]
    fn cut_and_flipped_bags_never_panic() {
        // Every byte of the small bag's records; a sample of the larger
        // (compressed, and uncompressed with custom types) ones.
        for (name, samples) in [
            ("example-unsorted-chunks.bag", usize::MAX),
            ("example-lz4.bag", 16),
            ("duck_dunk.bag", 16),
        ] {
            let orig = std::fs::read(bag_path(name)).unwrap();
            let dir = tempfile::tempdir().unwrap();
            let p = dir.path().join(name);
            let offsets: Vec<usize> = if samples == usize::MAX {
                (0..64).chain(4090..orig.len()).collect()
            } else {
                let step = orig.len() / samples;
                (0..orig.len()).step_by(step).chain(4117..4135).collect()
            };
            for &off in &offsets {
                let mut cut = orig.clone();
                cut.truncate(off);
                std::fs::write(&p, &cut).unwrap();
                let _ = first_error(&p);
                let mut flipped = orig.clone();
                flipped[off] ^= 0xff;
                std::fs::write(&p, &flipped).unwrap();
                let _ = first_error(&p);
            }
        }
    }

    #[test]
    fn generated_franka_bag_reads_with_gap_and_stamps_out_of_order() {
        let p = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../tests/data/bags/generated/franka_ros1.bag");
        let bag = Ros1Bag::open(&p).unwrap();
        assert!(bag.is_indexed() && bag.warnings().is_empty());
        let counts: BTreeMap<&str, u64> = bag
            .connections()
            .iter()
            .map(|c| (c.topic.as_str(), c.count.unwrap()))
            .collect();
        assert_eq!(
            counts.into_iter().collect::<Vec<_>>(),
            [
                ("/ee_pose", 200),
                ("/franka/gripper", 120),
                ("/franka/joint_states", 350),
                ("/task", 1)
            ]
        );
        let decs = decoders(&bag);
        let arm = bag
            .connections()
            .iter()
            .find(|c| c.topic == "/franka/joint_states")
            .unwrap();
        let (mut logs, mut stamps) = (Vec::new(), Vec::new());
        for m in bag.messages(&[arm.id]).unwrap() {
            let m = m.unwrap();
            let v = decs[&m.conn].decode(&m.data).unwrap();
            assert_eq!(v.path("name").and_then(Value::to_strings).unwrap().len(), 7);
            logs.push(m.log_time);
            stamps.push(v.path("header.stamp").and_then(Value::as_stamp_ns).unwrap());
        }
        let gaps = logs
            .windows(2)
            .filter(|w| w[1] - w[0] > 100_000_000)
            .count();
        assert_eq!(gaps, 1, "one 0.5 s hole");
        assert!(logs.windows(2).all(|w| w[0] < w[1]));
        let backwards = stamps.windows(2).filter(|w| w[1] < w[0]).count();
        assert_eq!(backwards, 2);
    }
}
