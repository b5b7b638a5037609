//! ROS 2 bags: a directory with `metadata.yaml` and one or more storage
//! files (MCAP or SQLite `.db3`), or a lone `.db3` file.
//!
//! `metadata.yaml` is authoritative for what the bag is (storage, file
//! order, topics, serialization format, compression) because the storage
//! files alone cannot say it: a `.db3` has no notion of being file 3 of 5,
//! and a bag recorded with a non-CDR middleware still labels its topics
//! `cdr` inside the files. Messages of all files are merged by log time, so
//! a split recording reads as one.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use super::mcap::McapFile;
use super::{strip_bare, BagFile, Connection, Encoding, Messages, RawMessage, RosError};

/// A stream of `(connection, log_time, data)` in log-time order.
pub(crate) type RawStream<'a, C> =
    Box<dyn Iterator<Item = Result<(C, u64, Vec<u8>), RosError>> + Send + 'a>;

/// Numbers a time-ordered stream per connection.
pub(crate) fn index_stream(stream: RawStream<'_, u32>) -> Messages<'_> {
    let mut next: HashMap<u32, u64> = HashMap::new();
    Box::new(stream.map(move |r| {
        r.map(|(conn, log_time, data)| {
            let i = next.entry(conn).or_insert(0);
            let index = *i;
            *i += 1;
            RawMessage {
                conn,
                log_time,
                index,
                data,
            }
        })
    }))
}

/// Merges time-ordered streams by log time; ties go to the earlier stream
/// (the earlier file of the bag).
pub(crate) fn merge_streams(streams: Vec<RawStream<'_, u32>>) -> RawStream<'_, u32> {
    if streams.len() == 1 {
        return streams
            .into_iter()
            .next()
            .unwrap_or_else(|| Box::new(std::iter::empty()));
    }
    let mut heads: Vec<Option<(u32, u64, Vec<u8>)>> = Vec::with_capacity(streams.len());
    let mut streams = streams;
    let mut failed = false;
    let mut started = false;
    Box::new(std::iter::from_fn(move || {
        if failed {
            return None;
        }
        if !started {
            started = true;
            for s in streams.iter_mut() {
                match s.next() {
                    Some(Ok(m)) => heads.push(Some(m)),
                    Some(Err(e)) => {
                        failed = true;
                        return Some(Err(e));
                    }
                    None => heads.push(None),
                }
            }
        }
        let best = heads
            .iter()
            .enumerate()
            .filter_map(|(i, h)| h.as_ref().map(|m| (m.1, i)))
            .min()?
            .1;
        let out = heads[best].take();
        match streams[best].next() {
            Some(Ok(m)) => heads[best] = Some(m),
            Some(Err(e)) => {
                failed = true;
                return Some(Err(e));
            }
            None => {}
        }
        out.map(Ok)
    }))
}

/// `metadata.yaml`, the fields this reader uses.
#[derive(Debug, serde::Deserialize)]
struct MetadataFile {
    rosbag2_bagfile_information: BagInfo,
}

#[derive(Debug, Default, serde::Deserialize)]
#[serde(default)]
struct BagInfo {
    version: u32,
    storage_identifier: String,
    relative_file_paths: Vec<String>,
    topics_with_message_count: Vec<TopicCount>,
    compression_format: String,
    compression_mode: String,
    custom_data: Option<BTreeMap<String, serde_yaml_ng::Value>>,
}

#[derive(Debug, Default, serde::Deserialize)]
#[serde(default)]
struct TopicCount {
    topic_metadata: TopicMeta,
    message_count: u64,
}

#[derive(Debug, Default, serde::Deserialize)]
#[serde(default)]
struct TopicMeta {
    name: String,
    #[serde(rename = "type")]
    msgtype: String,
    serialization_format: String,
    type_description_hash: Option<String>,
}

enum Storage {
    Mcap(Vec<McapFile>),
    Sqlite(Vec<Db3>),
}

/// A ROS 2 bag (directory or lone `.db3`).
pub struct Rosbag2 {
    path: PathBuf,
    format: &'static str,
    storage: Storage,
    connections: Vec<Connection>,
    /// Per storage file: its own topic/channel id to connection id.
    maps: Vec<HashMap<i64, u32>>,
    metadata: BTreeMap<String, String>,
    /// Messages are zstd-compressed one by one (`compression_mode: message`).
    message_zstd: bool,
}

/// Largest message accepted after message-level decompression.
const MAX_MESSAGE: u64 = 1 << 32;

impl Rosbag2 {
    /// Opens a bag directory (with `metadata.yaml`) or a `.db3` file.
    pub fn open(path: &Path) -> Result<Rosbag2, RosError> {
        if path.is_dir() {
            Self::open_dir(path)
        } else {
            Self::open_db3_files(path, &[path.to_path_buf()], None)
        }
    }

    fn open_dir(dir: &Path) -> Result<Rosbag2, RosError> {
        let meta_path = dir.join("metadata.yaml");
        let text = std::fs::read_to_string(&meta_path).map_err(|e| RosError::io(&meta_path, e))?;
        let meta: MetadataFile = serde_yaml_ng::from_str(&text).map_err(|e| {
            RosError::container(
                &meta_path,
                e.location().map(|l| l.index() as u64).unwrap_or(0),
                format!("not a rosbag2 metadata.yaml: {e}"),
            )
        })?;
        let info = meta.rosbag2_bagfile_information;
        for t in &info.topics_with_message_count {
            let f = &t.topic_metadata.serialization_format;
            if f != "cdr" {
                return Err(RosError::unsupported(
                    &meta_path,
                    format!(
                        "topic {}: serialization format {f:?} is not supported (only cdr)",
                        t.topic_metadata.name
                    ),
                ));
            }
        }
        let mode = info.compression_mode.to_ascii_lowercase();
        let cformat = info.compression_format.as_str();
        let compressed = !(mode.is_empty() || mode == "none");
        if compressed && cformat != "zstd" {
            return Err(RosError::unsupported(
                &meta_path,
                format!(
                    "compression format {cformat:?} (mode {mode}) is not supported (only zstd)"
                ),
            ));
        }
        let files: Vec<PathBuf> = info
            .relative_file_paths
            .iter()
            .map(|p| {
                let direct = dir.join(p);
                // Old bags list paths as `bagname/bagname_0.db3`.
                match (direct.exists(), Path::new(p).file_name()) {
                    (false, Some(name)) if dir.join(name).exists() => dir.join(name),
                    _ => direct,
                }
            })
            .collect();
        let mut metadata = BTreeMap::new();
        metadata.insert("rosbag2.version".into(), info.version.to_string());
        for (k, v) in info.custom_data.iter().flatten() {
            let v = match v {
                serde_yaml_ng::Value::String(s) => s.clone(),
                other => serde_yaml_ng::to_string(other)
                    .unwrap_or_default()
                    .trim()
                    .to_string(),
            };
            metadata.insert(format!("custom_data.{k}"), v);
        }
        let mut bag = match info.storage_identifier.as_str() {
            "mcap" => {
                let mut opened = Vec::new();
                for f in &files {
                    let mf = if compressed && mode == "file" {
                        let raw = std::fs::read(f).map_err(|e| RosError::io(f, e))?;
                        let bytes = zstd_bounded(&raw, u64::MAX >> 1)
                            .map_err(|e| RosError::container(f, 0, format!("zstd: {e}")))?;
                        McapFile::from_bytes(f, bytes)?
                    } else {
                        McapFile::open(f)?
                    };
                    opened.push(mf);
                }
                Self::from_mcap(dir, opened)
            }
            "sqlite3" => {
                if compressed && mode == "file" {
                    return Err(RosError::unsupported(
                        &meta_path,
                        "file-level compressed sqlite3 storage is not supported",
                    ));
                }
                Self::open_db3_files(dir, &files, Some(&info))?
            }
            other => {
                return Err(RosError::unsupported(
                    &meta_path,
                    format!("storage identifier {other:?} (expected mcap or sqlite3)"),
                ))
            }
        };
        bag.message_zstd = compressed && mode == "message";
        // Counts as metadata.yaml states them where the storage gave none.
        for c in bag.connections.iter_mut() {
            if c.count.is_none() {
                c.count = info
                    .topics_with_message_count
                    .iter()
                    .find(|t| t.topic_metadata.name == c.topic)
                    .map(|t| t.message_count);
            }
            if c.msgtype.is_empty() {
                if let Some(t) = info
                    .topics_with_message_count
                    .iter()
                    .find(|t| t.topic_metadata.name == c.topic)
                {
                    c.msgtype = t.topic_metadata.msgtype.clone();
                }
            }
        }
        for t in &info.topics_with_message_count {
            if let Some(h) = t
                .topic_metadata
                .type_description_hash
                .as_ref()
                .filter(|h| !h.is_empty())
            {
                metadata.insert(
                    format!("type_description_hash.{}", t.topic_metadata.name),
                    h.clone(),
                );
            }
        }
        metadata.extend(std::mem::take(&mut bag.metadata));
        bag.metadata = metadata;
        Ok(bag)
    }

    fn from_mcap(dir: &Path, files: Vec<McapFile>) -> Rosbag2 {
        let mut connections: Vec<Connection> = Vec::new();
        let mut by_topic: HashMap<String, u32> = HashMap::new();
        let mut maps = Vec::new();
        let mut metadata = BTreeMap::new();
        for f in &files {
            let mut map = HashMap::new();
            for ch in f.channels.values() {
                let id = *by_topic.entry(ch.topic.clone()).or_insert_with(|| {
                    let id = connections.len() as u32;
                    let mut c = ch.connection(id);
                    c.count = None;
                    connections.push(c);
                    id
                });
                if let (Some(n), Some(c)) = (ch.count, connections.get_mut(id as usize)) {
                    *c.count.get_or_insert(0) += n;
                }
                map.insert(ch.id as i64, id);
            }
            maps.push(map);
            metadata.extend(f.metadata.clone());
        }
        Rosbag2 {
            path: dir.to_path_buf(),
            format: "rosbag2-mcap",
            storage: Storage::Mcap(files),
            connections,
            maps,
            metadata,
            message_zstd: false,
        }
    }

    fn open_db3_files(
        root: &Path,
        files: &[PathBuf],
        info: Option<&BagInfo>,
    ) -> Result<Rosbag2, RosError> {
        let mut connections: Vec<Connection> = Vec::new();
        let mut by_topic: HashMap<String, u32> = HashMap::new();
        let mut maps = Vec::new();
        let mut dbs = Vec::new();
        for f in files {
            let db = Db3::open(f)?;
            let mut map = HashMap::new();
            for t in &db.topics {
                if info.is_none() && t.format != "cdr" {
                    return Err(RosError::unsupported(
                        f,
                        format!(
                            "topic {}: serialization format {:?} is not supported (only cdr)",
                            t.name, t.format
                        ),
                    ));
                }
                let id = *by_topic.entry(t.name.clone()).or_insert_with(|| {
                    let id = connections.len() as u32;
                    connections.push(Connection {
                        id,
                        topic: t.name.clone(),
                        msgtype: t.msgtype.clone(),
                        definition: None,
                        encoding: Encoding::Cdr,
                        count: Some(0),
                    });
                    id
                });
                let c = &mut connections[id as usize];
                if let Some(n) = c.count.as_mut() {
                    *n += t.count;
                }
                if c.definition.is_none() {
                    c.definition = db.definitions.get(&t.msgtype).cloned();
                }
                map.insert(t.id, id);
            }
            maps.push(map);
            dbs.push(db);
        }
        Ok(Rosbag2 {
            path: root.to_path_buf(),
            format: "rosbag2-sqlite3",
            storage: Storage::Sqlite(dbs),
            connections,
            maps,
            metadata: BTreeMap::new(),
            message_zstd: false,
        })
    }
}

fn zstd_bounded(data: &[u8], limit: u64) -> Result<Vec<u8>, String> {
    use std::io::Read;
    let dec = zstd::stream::read::Decoder::new(data).map_err(|e| e.to_string())?;
    let mut out = Vec::new();
    dec.take(limit.saturating_add(1))
        .read_to_end(&mut out)
        .map_err(|e| e.to_string())?;
    if out.len() as u64 > limit {
        return Err(format!("decompresses to more than {limit} bytes"));
    }
    Ok(out)
}

impl BagFile for Rosbag2 {
    fn path(&self) -> &Path {
        &self.path
    }
    fn format(&self) -> &'static str {
        self.format
    }
    fn connections(&self) -> &[Connection] {
        &self.connections
    }
    fn metadata(&self) -> &BTreeMap<String, String> {
        &self.metadata
    }
    fn files(&self) -> Vec<PathBuf> {
        match &self.storage {
            Storage::Mcap(fs) => fs.iter().map(|f| f.path().to_path_buf()).collect(),
            Storage::Sqlite(dbs) => dbs.iter().map(|d| d.path.clone()).collect(),
        }
    }
    fn messages(&self, conns: &[u32]) -> Result<Messages<'_>, RosError> {
        self.messages_bare(conns, &[])
    }
    fn messages_bare(&self, conns: &[u32], bare: &[u32]) -> Result<Messages<'_>, RosError> {
        for &c in conns {
            if c as usize >= self.connections.len() {
                return Err(RosError::unsupported(
                    &self.path,
                    format!("no connection with id {c}"),
                ));
            }
        }
        let want: BTreeSet<u32> = conns.iter().copied().collect();
        let mut streams: Vec<RawStream<'_, u32>> = Vec::new();
        match &self.storage {
            Storage::Mcap(files) => {
                for (f, map) in files.iter().zip(&self.maps) {
                    let filter: BTreeSet<u16> = map
                        .iter()
                        .filter(|(_, c)| want.is_empty() || want.contains(c))
                        .map(|(&ch, _)| ch as u16)
                        .collect();
                    if filter.is_empty() && !want.is_empty() {
                        continue;
                    }
                    // Per-message zstd must still be undone (and checked).
                    let bare_channels: BTreeSet<u16> = map
                        .iter()
                        .filter(|(_, c)| !self.message_zstd && bare.contains(c))
                        .map(|(&ch, _)| ch as u16)
                        .collect();
                    let map = map.clone();
                    let s = f.stream(&filter, &bare_channels)?;
                    streams.push(Box::new(s.map(move |r| {
                        r.map(|(ch, t, d)| {
                            (map.get(&(ch as i64)).copied().unwrap_or(u32::MAX), t, d)
                        })
                    })));
                }
            }
            Storage::Sqlite(dbs) => {
                for (db, map) in dbs.iter().zip(&self.maps) {
                    let ids: Vec<i64> = map
                        .iter()
                        .filter(|(_, c)| want.is_empty() || want.contains(c))
                        .map(|(&t, _)| t)
                        .collect();
                    if ids.is_empty() {
                        continue;
                    }
                    streams.push(Box::new(Db3Stream::new(db, ids, map.clone())));
                }
            }
        }
        let merged = merge_streams(streams);
        if self.message_zstd {
            let path = self.path.clone();
            let unzipped = index_stream(Box::new(merged.map(move |r| {
                r.and_then(|(c, t, d)| {
                    zstd_bounded(&d, MAX_MESSAGE)
                        .map(|d| (c, t, d))
                        .map_err(|e| RosError::container(&path, 0, format!("message zstd: {e}")))
                })
            })));
            return Ok(strip_bare(unzipped, bare));
        }
        // SQLite storage reads every selected row's bytes.
        Ok(strip_bare(index_stream(merged), bare))
    }
}

struct Db3Topic {
    id: i64,
    name: String,
    msgtype: String,
    format: String,
    count: u64,
}

/// One `.db3` file. The connection is behind a mutex: SQLite handles may
/// move between threads but not be shared, and a bag must be `Sync`.
struct Db3 {
    path: PathBuf,
    conn: Mutex<rusqlite::Connection>,
    topics: Vec<Db3Topic>,
    /// `message_definitions` (newer bags): type -> `.msg` text.
    definitions: HashMap<String, String>,
}

impl Db3 {
    fn open(path: &Path) -> Result<Db3, RosError> {
        let mut head = [0u8; 16];
        {
            use std::io::Read;
            let mut f = std::fs::File::open(path).map_err(|e| RosError::io(path, e))?;
            let n = f.read(&mut head).map_err(|e| RosError::io(path, e))?;
            if n < 16 || &head != b"SQLite format 3\0" {
                return Err(RosError::container(
                    path,
                    0,
                    "not an SQLite database (bad header)",
                ));
            }
        }
        let sql = |e: rusqlite::Error| RosError::container(path, 0, format!("sqlite: {e}"));
        let conn = rusqlite::Connection::open_with_flags(
            path,
            rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY | rusqlite::OpenFlags::SQLITE_OPEN_NO_MUTEX,
        )
        .map_err(sql)?;
        let mut counts: HashMap<i64, u64> = HashMap::new();
        {
            let mut st = conn
                .prepare("SELECT topic_id, COUNT(*) FROM messages GROUP BY topic_id")
                .map_err(sql)?;
            let rows = st
                .query_map([], |r| Ok((r.get::<_, i64>(0)?, r.get::<_, i64>(1)?)))
                .map_err(sql)?;
            for r in rows {
                let (t, n) = r.map_err(sql)?;
                counts.insert(t, n.max(0) as u64);
            }
        }
        let mut topics = Vec::new();
        {
            let mut st = conn
                .prepare("SELECT id, name, type, serialization_format FROM topics ORDER BY id")
                .map_err(sql)?;
            let rows = st
                .query_map([], |r| {
                    Ok((
                        r.get::<_, i64>(0)?,
                        r.get::<_, String>(1)?,
                        r.get::<_, String>(2)?,
                        r.get::<_, String>(3)?,
                    ))
                })
                .map_err(sql)?;
            for r in rows {
                let (id, name, msgtype, format) = r.map_err(sql)?;
                topics.push(Db3Topic {
                    id,
                    count: counts.get(&id).copied().unwrap_or(0),
                    name,
                    msgtype,
                    format,
                });
            }
        }
        let mut definitions = HashMap::new();
        let has_defs: bool = conn
            .query_row(
                "SELECT COUNT(*) FROM sqlite_master WHERE type='table' AND name='message_definitions'",
                [],
                |r| r.get::<_, i64>(0),
            )
            .map_err(sql)?
            > 0;
        if has_defs {
            let mut st = conn
                .prepare("SELECT topic_type, encoding, encoded_message_definition FROM message_definitions")
                .map_err(sql)?;
            let rows = st
                .query_map([], |r| {
                    Ok((
                        r.get::<_, String>(0)?,
                        r.get::<_, String>(1)?,
                        r.get::<_, String>(2)?,
                    ))
                })
                .map_err(sql)?;
            for r in rows {
                let (ty, enc, text) = r.map_err(sql)?;
                if enc == "ros2msg" && !text.is_empty() {
                    definitions.insert(ty, text);
                }
            }
        }
        Ok(Db3 {
            path: path.to_path_buf(),
            conn: Mutex::new(conn),
            topics,
            definitions,
        })
    }
}

/// Messages of one `.db3` in (timestamp, id) order, read in pages so the
/// whole file is never held in memory and no SQLite handle is held across
/// `next` calls.
struct Db3Stream<'a> {
    db: &'a Db3,
    sql: String,
    map: HashMap<i64, u32>,
    last: Option<(i64, i64)>,
    page: std::vec::IntoIter<(i64, i64, i64, Vec<u8>)>,
    done: bool,
}

const PAGE: usize = 2048;

impl<'a> Db3Stream<'a> {
    fn new(db: &'a Db3, ids: Vec<i64>, map: HashMap<i64, u32>) -> Db3Stream<'a> {
        let list = ids
            .iter()
            .map(|i| i.to_string())
            .collect::<Vec<_>>()
            .join(",");
        let sql = format!(
            "SELECT id, topic_id, timestamp, data FROM messages \
             WHERE topic_id IN ({list}) AND (timestamp > ?1 OR (timestamp = ?1 AND id > ?2)) \
             ORDER BY timestamp, id LIMIT {PAGE}"
        );
        Db3Stream {
            db,
            sql,
            map,
            last: None,
            page: Vec::new().into_iter(),
            done: false,
        }
    }

    fn fetch(&mut self) -> Result<(), RosError> {
        let path = &self.db.path;
        let sql = |e: rusqlite::Error| RosError::container(path, 0, format!("sqlite: {e}"));
        let conn = self
            .db
            .conn
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let mut st = conn.prepare_cached(&self.sql).map_err(sql)?;
        let (t, i) = self.last.unwrap_or((i64::MIN, i64::MIN));
        let rows = st
            .query_map([t, i], |r| {
                Ok((
                    r.get::<_, i64>(0)?,
                    r.get::<_, i64>(1)?,
                    r.get::<_, i64>(2)?,
                    r.get::<_, Vec<u8>>(3)?,
                ))
            })
            .map_err(sql)?;
        let mut page = Vec::new();
        for r in rows {
            page.push(r.map_err(sql)?);
        }
        if page.len() < PAGE {
            self.done = true;
        }
        if let Some(l) = page.last() {
            self.last = Some((l.2, l.0));
        }
        self.page = page.into_iter();
        Ok(())
    }
}

impl Iterator for Db3Stream<'_> {
    type Item = Result<(u32, u64, Vec<u8>), RosError>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            if let Some((id, topic, t, data)) = self.page.next() {
                if t < 0 {
                    return Some(Err(RosError::container(
                        &self.db.path,
                        0,
                        format!("message row {id}: negative timestamp {t}"),
                    )));
                }
                let conn = self.map.get(&topic).copied().unwrap_or(u32::MAX);
                return Some(Ok((conn, t as u64, data)));
            }
            if self.done {
                return None;
            }
            if let Err(e) = self.fetch() {
                self.done = true;
                return Some(Err(e));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn not_sqlite_and_not_yaml_are_clear_errors() {
        let dir = tempfile::tempdir().unwrap();
        let db = dir.path().join("x.db3");
        std::fs::write(&db, b"this is not a database at all").unwrap();
        let e = Rosbag2::open(&db).err().unwrap();
        assert!(
            e.to_string().contains("x.db3") && e.to_string().contains("not an SQLite"),
            "{e}"
        );
        std::fs::write(
            dir.path().join("metadata.yaml"),
            "rosbag2_bagfile_information: [: {",
        )
        .unwrap();
        let e = Rosbag2::open(dir.path()).err().unwrap();
        assert!(e.to_string().contains("metadata.yaml"), "{e}");
        assert!(matches!(e, RosError::Container { .. }), "{e:?}");
    }

    #[test]
    fn merge_is_by_time_then_stream() {
        let a: RawStream<'_, u32> =
            Box::new(vec![Ok((0, 1, vec![])), Ok((0, 5, vec![]))].into_iter());
        let b: RawStream<'_, u32> =
            Box::new(vec![Ok((1, 1, vec![])), Ok((1, 3, vec![]))].into_iter());
        let got: Vec<(u32, u64)> = merge_streams(vec![a, b])
            .map(|r| r.map(|(c, t, _)| (c, t)).unwrap())
            .collect();
        assert_eq!(got, vec![(0, 1), (1, 1), (1, 3), (0, 5)]);
    }
}
