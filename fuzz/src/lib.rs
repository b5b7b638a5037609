//! The bodies of the fuzz targets, shared with `tests/fuzz_regressions.rs`
//! (which includes this file by path) so a crasher found by libFuzzer is
//! replayed by the ordinary test suite through exactly the same calls.
//!
//! Every function takes arbitrary bytes and must return without panicking,
//! without looping forever and without allocating more than the input can
//! justify; the errors themselves are expected and discarded. Readers that
//! only open paths get the bytes through a per-process scratch file, so
//! the fuzzed code is the code the pipeline runs, not an in-memory variant.

use std::io::Cursor;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use recordings::msgdef::{self, Schema};
use recordings::{cdr, ros1ser, BagFile, Connection, Decoder, McapBag, RawMessage};

/// The targets, by name (the `fuzz_targets/<name>.rs` files and the
/// `fuzz/regressions/<name>/` folders).
pub const TARGETS: &[&str] = &[
    "mcap", "cdr", "ros1bag", "ros1msg", "msgdef", "tfrecord", "manifest",
];

/// Run the named target's body on `data`.
pub fn run_target(name: &str, data: &[u8]) {
    match name {
        "mcap" => mcap(data),
        "cdr" => cdr_message(data),
        "ros1bag" => ros1bag(data),
        "ros1msg" => ros1_message(data),
        "msgdef" => message_definition(data),
        "tfrecord" => tfrecord(data),
        "manifest" => manifest(data),
        other => panic!("no fuzz target {other}"),
    }
}

fn repo() -> PathBuf {
    // fuzz/ sits in the repository root.
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .ancestors()
        .find(|p| p.join("tests/data/bags").is_dir())
        .expect("the repository with tests/data/bags")
        .to_path_buf()
}

/// A scratch file unique to this process and thread, holding `data`.
fn scratch(ext: &str, data: &[u8]) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("vla-fuzz-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("scratch dir");
    let tid = format!("{:?}", std::thread::current().id())
        .chars()
        .filter(char::is_ascii_digit)
        .collect::<String>();
    let p = dir.join(format!("input-{tid}.{ext}"));
    std::fs::write(&p, data).expect("scratch file");
    p
}

/// Open, list and decode everything a recording holds, the way ingest
/// does: decoders from the recorded definitions, messages in log order.
fn read_recording(bag: &dyn BagFile) {
    let decoders: Vec<Option<Decoder>> = bag
        .connections()
        .iter()
        .map(|c| Decoder::new(c, bag.path(), None).ok())
        .collect();
    let ids: Vec<u32> = bag.connections().iter().map(|c| c.id).collect();
    let Ok(msgs) = bag.messages(&[]) else {
        return;
    };
    for m in msgs.take(100_000) {
        let Ok(m) = m else { break };
        if let Some(Some(d)) = ids.iter().position(|&i| i == m.conn).map(|i| &decoders[i]) {
            let _ = d.decode(&m);
            let _ = d.decode_generic(&m.data);
        }
    }
}

pub fn mcap(data: &[u8]) {
    let p = scratch("mcap", data);
    if let Ok(bag) = McapBag::open(&p) {
        read_recording(&bag);
    }
}

pub fn ros1bag(data: &[u8]) {
    let p = scratch("bag", data);
    if let Ok(bag) = recordings::rosbag1::Ros1Bag::open(&p) {
        read_recording(&bag);
    }
}

/// Real schemas (type name, connection) from bundled recordings, sorted by
/// normalized type name; a message input's first byte picks one.
fn schemas(files: &[&str]) -> Vec<(String, Connection)> {
    let mut out: Vec<(String, Connection)> = Vec::new();
    for f in files {
        let path = repo().join(f);
        let bag = recordings::open_bag(&path).expect("bundled recording opens");
        for c in bag.connections() {
            let name = msgdef::normalize_type_name(&c.msgtype);
            if !out.iter().any(|(n, _)| *n == name) {
                out.push((name, c.clone()));
            }
        }
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

/// The CDR schemas: the Franka recording's JointState, PoseStamped and
/// String, and rosbag2's `cdr_test` Arrays and BasicTypes.
pub fn cdr_schemas() -> &'static [(String, Connection)] {
    static S: OnceLock<Vec<(String, Connection)>> = OnceLock::new();
    S.get_or_init(|| {
        schemas(&[
            "tests/data/bags/generated/franka_mcap_zstd/franka_mcap_zstd.mcap",
            "tests/data/bags/rosbag2/rosbag2_tests/resources/mcap/cdr_test/cdr_test_0.mcap",
        ])
    })
}

/// The ROS 1 schemas: the Franka bag's and the WX200 bag's types.
pub fn ros1_schemas() -> &'static [(String, Connection)] {
    static S: OnceLock<Vec<(String, Connection)>> = OnceLock::new();
    S.get_or_init(|| {
        schemas(&[
            "tests/data/bags/generated/franka_ros1.bag",
            "tests/data/bags/ros1/waist_diagnostics.bag",
        ])
    })
}

fn decode_with(set: &[(String, Connection)], data: &[u8], generic: fn(&Schema, &[u8])) {
    let Some((&pick, msg)) = data.split_first() else {
        return;
    };
    let (_, conn) = &set[pick as usize % set.len()];
    let d = Decoder::new(conn, Path::new("fuzz-input"), None).expect("bundled schema parses");
    generic(d.schema(), msg);
    let raw = RawMessage {
        conn: conn.id,
        log_time: 0,
        index: 0,
        data: msg.to_vec(),
    };
    // The decoder's fast path (where the type has one) must agree with
    // the generic walk on what is valid.
    let fast = d.decode(&raw).is_ok();
    let slow = d.decode_generic(msg).is_ok();
    assert_eq!(fast, slow, "fast path and generic decoder disagree");
    // So must the typed extractor of the type's top-level fields.
    let names: Vec<&str> = d
        .schema()
        .types
        .get(&d.schema().root)
        .map(|t| t.fields.iter().map(|f| f.name.as_str()).collect())
        .unwrap_or_default();
    if let Some(p) = d.projection(&names) {
        let mut scratch = recordings::projection::Scratch::default();
        let projected = p.read(msg, &mut scratch).is_ok();
        assert_eq!(
            projected, slow,
            "typed extractor and generic decoder disagree"
        );
    }
}

pub fn cdr_message(data: &[u8]) {
    decode_with(cdr_schemas(), data, |s, b| {
        let _ = cdr::decode(s, b);
    });
}

pub fn ros1_message(data: &[u8]) {
    decode_with(ros1_schemas(), data, |s, b| {
        let _ = ros1ser::decode(s, b);
    });
}

/// First line: the root type name; the rest: the definition text.
pub fn message_definition(data: &[u8]) {
    let text = String::from_utf8_lossy(data);
    let (root, body) = text.split_once('\n').unwrap_or(("pkg/msg/Root", &text));
    let _ = msgdef::parse(root, body);
}

/// The bytes as a TFRecord file (framing, CRCs, each record as an
/// Example, the streamed feature lookup), and as one Example on its own
/// (CRCs make it rare for mutated records to get that far).
pub fn tfrecord(data: &[u8]) {
    use ingest::formats::example_proto::{parse_example, parse_feature, MessageReader};
    use ingest::formats::tfrecord::RecordReader;
    let example = |rec: &[u8]| {
        if let Ok(ex) = parse_example(rec) {
            let keys: Vec<&str> = ex.features.keys().copied().collect();
            let _ = keys.iter().map(|k| ex.features[k].len()).sum::<usize>();
            let mut c = Cursor::new(rec);
            if let Some(k) = keys.first() {
                if let Ok(Some(f)) = MessageReader::new(&mut c, rec.len() as u64).find_feature(k) {
                    let _ = parse_feature(&f);
                }
            }
        }
        let mut c = Cursor::new(rec);
        let _ = MessageReader::new(&mut c, rec.len() as u64).find_feature("steps/action");
        let _ = parse_feature(rec);
    };
    let mut r = RecordReader::new(Cursor::new(data), data.len() as u64);
    while let Ok(Some(len)) = r.next_header() {
        match r.read_data(len) {
            Ok(rec) => example(&rec),
            Err(_) => break,
        }
    }
    example(data);
}

/// A `manifest.json`: parse, validate, and open it as a dataset (with no
/// shard files present, so every name it lists must fail cleanly).
pub fn manifest(data: &[u8]) {
    if let Ok(m) = serde_json::from_slice::<shards::Manifest>(data) {
        let _ = m.validate(Path::new("manifest.json"));
    }
    let p = scratch("json", data);
    let dir = p.with_extension("dataset");
    std::fs::create_dir_all(&dir).expect("scratch dataset dir");
    std::fs::rename(&p, dir.join("manifest.json")).expect("scratch manifest");
    if let Ok(ds) = shards::ShardDataset::open(&dir) {
        let _ = ds.verify();
    }
}
