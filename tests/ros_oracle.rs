//! Native ROS readers and decoders against `rosbags`, on every bundled bag.
//!
//! Each bag under tests/data/bags/ is decoded natively (`open_bag` +
//! `Decoder`) and by `rosbags` (tests/python/rosbags_dump.py run with
//! `$PIPELINE_PYTHON`), and the two are compared message by message as
//! canonical JSON. A bag or topic one side cannot read must be rejected by
//! the other too.

mod common;

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use common::*;
use recordings::msgdef::{ArrayKind, BaseType, Primitive, Schema};
use recordings::projection::{Fields, Scratch};
use recordings::python::{rosbags_decode_all, RosbagsTypestore};
use recordings::{open_bag, Decoder, DefinitionSource, RosError};

fn bags_root() -> PathBuf {
    repo().join("tests/data/bags")
}

/// Every recording under tests/data/bags: bag directories (with
/// metadata.yaml) and lone .mcap/.db3/.bag files outside them.
fn all_bags() -> Vec<PathBuf> {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
        if dir.join("metadata.yaml").is_file() {
            out.push(dir.to_path_buf());
            return;
        }
        let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        entries.sort();
        for p in entries {
            if p.is_dir() {
                walk(&p, out);
            } else if matches!(
                p.extension().and_then(|e| e.to_str()),
                Some("mcap" | "db3" | "bag")
            ) {
                out.push(p);
            }
        }
    }
    let mut out = Vec::new();
    walk(&bags_root(), &mut out);
    out
}

fn is_ros1(bag: &Path) -> bool {
    bag.extension().is_some_and(|e| e == "bag")
}

#[derive(Debug, Default)]
struct Decoded {
    bag_error: Option<String>,
    /// topic -> (log_time, canonical JSON) in order.
    rows: BTreeMap<String, Vec<(u64, String)>>,
    topic_errors: BTreeMap<String, String>,
}

fn native(bag: &Path, store: &dyn DefinitionSource) -> Decoded {
    let mut d = Decoded::default();
    let b = match open_bag(bag) {
        Ok(b) => b,
        Err(e) => {
            d.bag_error = Some(e.to_string());
            return d;
        }
    };
    let mut decoders = BTreeMap::new();
    for c in b.connections() {
        match Decoder::new(c, b.path(), Some(store)) {
            Ok(dec) => {
                decoders.insert(c.id, (c.topic.clone(), dec));
            }
            Err(e) => {
                d.topic_errors.insert(c.topic.clone(), e.to_string());
            }
        }
    }
    let msgs = match b.messages(&[]) {
        Ok(m) => m,
        Err(e) => {
            d.bag_error = Some(e.to_string());
            return d;
        }
    };
    let mut last = 0u64;
    for m in msgs {
        let m = match m {
            Ok(m) => m,
            Err(e) => {
                d.bag_error = Some(e.to_string());
                return d;
            }
        };
        assert!(
            m.log_time >= last,
            "{}: messages out of log-time order",
            bag.display()
        );
        last = m.log_time;
        let Some((topic, dec)) = decoders.get(&m.conn) else {
            continue;
        };
        if d.topic_errors.contains_key(topic) {
            continue;
        }
        match dec.decode(&m) {
            Ok(v) => d
                .rows
                .entry(topic.clone())
                .or_default()
                .push((m.log_time, v.to_canonical_json())),
            Err(e) => {
                d.rows.remove(topic);
                d.topic_errors.insert(topic.clone(), e.to_string());
            }
        }
    }
    d
}

fn rosbags(bag: &Path) -> Decoded {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("dump.jsonl");
    let o = std::process::Command::new(python())
        .arg(repo().join("tests/python/rosbags_dump.py"))
        .arg(bag)
        .arg(&out)
        .output()
        .expect("rosbags_dump.py runs");
    let text = std::fs::read_to_string(&out).unwrap_or_default();
    let mut d = Decoded::default();
    if o.status.code() == Some(3) {
        let v: serde_json::Value = serde_json::from_str(text.trim()).unwrap();
        d.bag_error = Some(v["bag_error"].as_str().unwrap().to_string());
        return d;
    }
    assert!(
        o.status.success(),
        "rosbags_dump.py failed on {}: {}",
        bag.display(),
        String::from_utf8_lossy(&o.stderr)
    );
    for line in text.lines() {
        if line.contains("\"error\":") && !line.contains("\"value\":") {
            let v: serde_json::Value = serde_json::from_str(line).unwrap();
            d.topic_errors.insert(
                v["topic"].as_str().unwrap().to_string(),
                v["error"].as_str().unwrap().to_string(),
            );
            continue;
        }
        // {"topic":T,"log_time":N,"value":V}: V is kept as text (re-parsing
        // would normalize the float forms under comparison).
        let (head, value) = line.split_once(",\"value\":").unwrap();
        let value = &value[..value.len() - 1];
        let h: serde_json::Value = serde_json::from_str(&format!("{head}}}")).unwrap();
        d.rows
            .entry(h["topic"].as_str().unwrap().to_string())
            .or_default()
            .push((h["log_time"].as_u64().unwrap(), value.to_string()));
    }
    d
}

fn short(p: &Path) -> String {
    p.strip_prefix(bags_root())
        .unwrap_or(p)
        .display()
        .to_string()
}

#[test]
fn native_decoding_equals_rosbags_on_every_bag() {
    let ros2 = RosbagsTypestore::new("ros2_humble").expect("rosbags typestore");
    let ros1 = RosbagsTypestore::new("ros1_noetic").expect("rosbags typestore");
    let bags = all_bags();
    assert!(bags.len() >= 20, "only {} bags found", bags.len());
    let mut report = Vec::new();
    let mut total = 0usize;
    let mut failures = Vec::new();
    for bag in &bags {
        let store: &dyn DefinitionSource = if is_ros1(bag) { &ros1 } else { &ros2 };
        let n = native(bag, store);
        let r = rosbags(bag);
        let name = short(bag);
        match (&n.bag_error, &r.bag_error) {
            (Some(ne), Some(re)) => {
                report.push(format!(
                    "{name}: rejected by both (native: {ne}; rosbags: {re})"
                ));
                continue;
            }
            (Some(ne), None) => {
                failures.push(format!("{name}: native rejects ({ne}), rosbags reads it"));
                continue;
            }
            (None, Some(re)) => {
                failures.push(format!("{name}: rosbags rejects ({re}), native reads it"));
                continue;
            }
            (None, None) => {}
        }
        let topics: BTreeSet<&String> = n
            .rows
            .keys()
            .chain(r.rows.keys())
            .chain(n.topic_errors.keys())
            .chain(r.topic_errors.keys())
            .collect();
        let mut compared = 0usize;
        let mut rejected = Vec::new();
        for t in topics {
            let nr = n.rows.get(t).map(Vec::as_slice).unwrap_or(&[]);
            let rr = r.rows.get(t).map(Vec::as_slice).unwrap_or(&[]);
            match (n.topic_errors.get(t), r.topic_errors.get(t)) {
                (Some(_), Some(_)) => rejected.push(format!("{t} (both)")),
                // rosbags yields no messages of a topic whose type it does
                // not know in some bags instead of failing; natively the
                // topic must then be undecodable too.
                (Some(_), None) if rr.is_empty() => {
                    rejected.push(format!("{t} (native; rosbags reads no messages)"))
                }
                (Some(ne), None) => failures.push(format!(
                    "{name}: topic {t}: native rejects ({ne}), rosbags decodes {}",
                    rr.len()
                )),
                (None, Some(re)) => failures.push(format!(
                    "{name}: topic {t}: rosbags rejects ({re}), native decodes {}",
                    nr.len()
                )),
                (None, None) => {
                    if nr.len() != rr.len() {
                        failures.push(format!(
                            "{name}: topic {t}: {} native messages, {} from rosbags",
                            nr.len(),
                            rr.len()
                        ));
                    } else if let Some(i) = (0..nr.len()).find(|&i| nr[i] != rr[i]) {
                        failures.push(format!(
                            "{name}: topic {t}: message {i} differs:\n  native  {:?}\n  rosbags {:?}",
                            nr[i], rr[i]
                        ));
                    } else {
                        compared += nr.len();
                    }
                }
            }
        }
        total += compared;
        report.push(format!(
            "{name}: {compared} messages equal{}",
            if rejected.is_empty() {
                String::new()
            } else {
                format!("; rejected topics: {}", rejected.join(", "))
            }
        ));
    }
    println!("{} bags, {total} messages compared", bags.len());
    for l in &report {
        println!("  {l}");
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
    assert!(total > 40_000, "only {total} messages compared");
}

fn rosbag2(rel: &str) -> PathBuf {
    bags_root().join("rosbag2").join(rel)
}

#[test]
fn pyo3_path_equals_subprocess_and_native() {
    let ros2 = RosbagsTypestore::new("ros2_humble").unwrap();
    for bag in [
        rosbag2("rosbag2_tests/resources/mcap/cdr_test"),
        rosbag2("rosbag2_py/test/resources/sqlite3/wbag"),
    ] {
        let inproc = rosbags_decode_all(&bag).unwrap();
        assert!(!inproc.is_empty());
        let sub = rosbags(&bag);
        let n = native(&bag, &ros2);
        for (label, d) in [("subprocess", &sub), ("native", &n)] {
            let mut per_topic: BTreeMap<String, Vec<(u64, String)>> = BTreeMap::new();
            for (t, lt, v) in &inproc {
                per_topic
                    .entry(t.clone())
                    .or_default()
                    .push((*lt, v.clone()));
            }
            assert_eq!(per_topic, d.rows, "{label} vs pyo3 on {}", bag.display());
        }
    }
    let e =
        rosbags_decode_all(&rosbag2("rosbag2_tests/resources/mcap/wrong_rmw_test")).unwrap_err();
    assert!(e.to_string().contains("wrong_format"), "{e}");
}

#[test]
fn typestore_supplies_definitions_old_bags_lack() {
    let ros2 = RosbagsTypestore::new("ros2_humble").unwrap();
    let def = ros2.definition("std_msgs/msg/String").unwrap();
    assert!(def.contains("string data"), "{def}");
    assert!(ros2.definition("no_such_pkg/msg/Nope").is_none());
    // wbag's .db3 files carry no definitions: without a typestore the
    // topics cannot be decoded, with one they can.
    let bag = open_bag(&rosbag2("rosbag2_py/test/resources/sqlite3/wbag")).unwrap();
    let c = &bag.connections()[0];
    assert!(c.definition.is_none());
    let e = Decoder::new(c, bag.path(), None).err().unwrap();
    assert!(matches!(e, RosError::Definition { .. }), "{e:?}");
    assert!(Decoder::new(c, bag.path(), Some(&ros2)).is_ok());
}

#[test]
fn cdr_test_mcap_and_db3_decode_identically() {
    let ros2 = RosbagsTypestore::new("ros2_humble").unwrap();
    let m = native(&rosbag2("rosbag2_tests/resources/mcap/cdr_test"), &ros2);
    let s = native(&rosbag2("rosbag2_tests/resources/sqlite3/cdr_test"), &ros2);
    assert!(m.bag_error.is_none() && m.topic_errors.is_empty(), "{m:?}");
    assert_eq!(m.rows.values().map(Vec::len).sum::<usize>(), 7);
    assert_eq!(m.rows, s.rows);
}

/// `topic -> message_count` (non-zero ones) from a metadata.yaml's
/// `topics_with_message_count`, read line by line (entries list
/// `message_count` before or after their `topic_metadata`).
fn yaml_counts(dir: &Path) -> BTreeMap<String, u64> {
    let text = std::fs::read_to_string(dir.join("metadata.yaml")).unwrap();
    let indent = |l: &str| l.len() - l.trim_start().len();
    let mut lines = text
        .lines()
        .skip_while(|l| l.trim() != "topics_with_message_count:");
    let section = indent(lines.next().expect("topics_with_message_count"));
    let mut entries: Vec<(Option<String>, Option<u64>)> = Vec::new();
    for line in lines {
        if !line.trim().is_empty() && indent(line) <= section && !line.trim().starts_with("- ") {
            break;
        }
        let mut l = line.trim();
        if let Some(rest) = l.strip_prefix("- ") {
            entries.push((None, None));
            l = rest;
        }
        let Some(e) = entries.last_mut() else {
            continue;
        };
        if let Some(n) = l.strip_prefix("name: ") {
            e.0.get_or_insert(n.trim_matches('"').to_string());
        } else if let Some(c) = l.strip_prefix("message_count: ") {
            e.1.get_or_insert(c.parse().unwrap());
        }
    }
    entries
        .into_iter()
        .filter_map(|(n, c)| Some((n?, c?)))
        .filter(|(_, c)| *c > 0)
        .collect()
}

#[test]
fn counts_equal_metadata_yaml_and_empty_bag_is_empty() {
    for rel in [
        "rosbag2_py/test/resources/mcap/talker",
        "rosbag2_py/test/resources/sqlite3/talker",
        "rosbag2_py/test/resources/mcap/wbag",
        "rosbag2_py/test/resources/sqlite3/wbag",
    ] {
        let dir = rosbag2(rel);
        let want = yaml_counts(&dir);
        assert!(!want.is_empty(), "{rel}");
        let bag = open_bag(&dir).unwrap();
        if rel.ends_with("wbag") {
            assert_eq!(bag.files().len(), 5, "{rel}");
        }
        let mut got: BTreeMap<String, u64> = BTreeMap::new();
        for m in bag.messages(&[]).unwrap() {
            let m = m.unwrap();
            let topic = &bag
                .connections()
                .iter()
                .find(|c| c.id == m.conn)
                .unwrap()
                .topic;
            *got.entry(topic.clone()).or_default() += 1;
        }
        assert_eq!(got, want, "{rel}");
    }
    let empty = open_bag(&rosbag2("ros2bag/test/resources/empty_bag")).unwrap();
    assert_eq!(empty.messages(&[]).unwrap().count(), 0);
}

#[test]
fn wrong_serialization_format_is_rejected_naming_topic_and_format() {
    for storage in ["mcap", "sqlite3"] {
        let dir = rosbag2(&format!("rosbag2_tests/resources/{storage}/wrong_rmw_test"));
        let e = open_bag(&dir).err().unwrap();
        let s = e.to_string();
        assert!(matches!(e, RosError::Unsupported { .. }), "{e:?}");
        assert!(s.contains("wrong_format") && s.contains("topic /"), "{s}");
        assert!(s.contains("metadata.yaml"), "{s}");
    }
    let e = open_bag(&repo().join("Cargo.toml")).err().unwrap();
    assert!(e.to_string().contains("not a recording"), "{e}");
}

/// Set in the child processes of
/// [`typestore_and_oracle_initialise_from_many_threads_at_once`].
const STRESS_CHILD: &str = "ROS_ORACLE_STRESS_CHILD";

/// The interpreter's one-time set-up (venv on `sys.path`, the dump module)
/// runs while attached, and importing gives up the GIL: with a plain once
/// cell a second attached thread could block on the cell while holding
/// the GIL the first one needs. The race only exists before the first
/// initialisation, so each attempt is a fresh process in which many
/// threads open a typestore and run the oracle at the same instant; a
/// process that does not finish in time is a deadlock.
#[test]
fn typestore_and_oracle_initialise_from_many_threads_at_once() {
    const THREADS: usize = 16;
    if std::env::var_os(STRESS_CHILD).is_some() {
        let barrier = std::sync::Barrier::new(THREADS);
        let bag = rosbag2("rosbag2_py/test/resources/mcap/talker");
        std::thread::scope(|s| {
            for i in 0..THREADS {
                let (barrier, bag) = (&barrier, &bag);
                s.spawn(move || {
                    barrier.wait();
                    if i % 2 == 0 {
                        let store = RosbagsTypestore::new("ros2_humble").unwrap();
                        assert!(store.definition("std_msgs/msg/String").is_some());
                    } else {
                        assert!(!rosbags_decode_all(bag).unwrap().is_empty());
                    }
                });
            }
        });
        return;
    }
    const PROCESSES: usize = 6;
    let limit = std::time::Duration::from_secs(90);
    for attempt in 0..PROCESSES {
        let mut child = std::process::Command::new(std::env::current_exe().unwrap())
            .args([
                "typestore_and_oracle_initialise_from_many_threads_at_once",
                "--exact",
                "--test-threads=1",
            ])
            .env(STRESS_CHILD, "1")
            .stdout(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let start = std::time::Instant::now();
        let status = loop {
            if let Some(st) = child.try_wait().unwrap() {
                break st;
            }
            if start.elapsed() > limit {
                child.kill().ok();
                child.wait().ok();
                panic!(
                    "attempt {attempt}: {THREADS} threads initialising rosbags did not finish in {limit:?} (deadlock)"
                );
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        };
        assert!(
            status.success(),
            "attempt {attempt}: child failed: {status}"
        );
    }
}

/// Every path a projection can take from messages of `schema`: each field
/// reached through single nested messages (leaves), and separately each
/// nested message named whole (a projection holds no path under another).
fn projection_paths(schema: &Schema) -> (Vec<String>, Vec<String>) {
    fn walk(
        schema: &Schema,
        ty: &str,
        prefix: &str,
        leaves: &mut Vec<String>,
        wholes: &mut Vec<String>,
    ) {
        for f in &schema.types[ty].fields {
            let path = format!("{prefix}{}", f.name);
            match (&f.base, f.array) {
                (BaseType::Message(sub), ArrayKind::Single) => {
                    wholes.push(path.clone());
                    walk(schema, sub, &format!("{path}."), leaves, wholes);
                }
                (BaseType::Message(_), _) => {}
                (BaseType::Primitive(Primitive::Time | Primitive::Duration), _) => {}
                (BaseType::Primitive(Primitive::WString), a) if a != ArrayKind::Single => {}
                _ => leaves.push(path),
            }
        }
    }
    let (mut leaves, mut wholes) = (Vec::new(), Vec::new());
    walk(schema, &schema.root, "", &mut leaves, &mut wholes);
    leaves.push("no_such_field".into());
    (leaves, wholes)
}

/// What every lookup answers for `path`, floats by their bits.
fn lookups(m: &impl Fields, path: &str) -> String {
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    format!(
        "{path}: has {} number {:?} numbers {:?} strings {:?} stamp {:?}",
        m.has(path),
        m.number(path).map(f64::to_bits),
        m.numbers(path).map(|v| bits(&v)),
        m.strings(path),
        m.stamp_ns(path)
    )
}

#[test]
fn typed_extraction_answers_what_the_decoded_message_answers_on_every_bag() {
    let ros2 = RosbagsTypestore::new("ros2_humble").expect("rosbags typestore");
    let (mut messages, mut lookups_equal, mut cuts) = (0usize, 0usize, 0usize);
    let mut schemas = BTreeSet::new();
    for bag in all_bags().iter().filter(|b| !is_ros1(b)) {
        let Ok(b) = open_bag(bag) else { continue };
        let mut projected = BTreeMap::new();
        for c in b.connections() {
            let Ok(d) = Decoder::new(c, b.path(), Some(&ros2)) else {
                continue;
            };
            let (leaves, wholes) = projection_paths(d.schema());
            let mut ps = Vec::new();
            for paths in std::iter::once(leaves).chain(wholes.into_iter().map(|w| vec![w])) {
                let refs: Vec<&str> = paths.iter().map(String::as_str).collect();
                let p = d.projection(&refs).unwrap_or_else(|| {
                    panic!("{}: {}: no projection of {refs:?}", short(bag), c.topic)
                });
                ps.push((p, paths));
            }
            schemas.insert(d.schema().root.clone());
            projected.insert(c.id, (d, ps));
        }
        let Ok(msgs) = b.messages(&[]) else { continue };
        let mut scratch = Scratch::default();
        for m in msgs {
            let Ok(m) = m else { break };
            let Some((d, ps)) = projected.get(&m.conn) else {
                continue;
            };
            let Ok(v) = d.decode_generic(&m.data) else {
                continue;
            };
            messages += 1;
            for (p, paths) in ps {
                let got = p.read(&m.data, &mut scratch).unwrap_or_else(|e| {
                    panic!(
                        "{}: message {}: the decoder reads it, the projection: {e}",
                        short(bag),
                        m.index
                    )
                });
                for path in paths {
                    assert_eq!(
                        lookups(&got, path),
                        lookups(&v, path),
                        "{}: message {}",
                        short(bag),
                        m.index
                    );
                    lookups_equal += 1;
                }
            }
            // Cut short or padded too long: the two agree on what is valid.
            let n = m.data.len();
            for cut in [4, n / 3, n / 2, n.saturating_sub(5), n.saturating_sub(1)] {
                let data = &m.data[..cut.min(n)];
                for (p, paths) in ps {
                    let ok = p.read(data, &mut scratch).is_ok();
                    assert_eq!(
                        ok,
                        d.decode_generic(data).is_ok(),
                        "{}: {} message {} cut at {cut}, taking {paths:?}",
                        short(bag),
                        d.schema().root,
                        m.index
                    );
                    cuts += 1;
                }
            }
        }
    }
    println!(
        "{messages} messages of {} types, {lookups_equal} lookups equal, {cuts} cut messages agree",
        schemas.len()
    );
    for ty in [
        "sensor_msgs/msg/JointState",
        "geometry_msgs/msg/PoseStamped",
        "std_msgs/msg/String",
    ] {
        assert!(schemas.contains(ty), "no {ty} among {schemas:?}");
    }
    assert!(
        schemas.len() >= 10,
        "only {} message types: {schemas:?}",
        schemas.len()
    );
    assert!(messages > 10_000, "only {messages} messages");
}

#[test]
fn bare_connections_give_the_same_messages_without_their_bytes_on_every_bag() {
    let (mut bags, mut stripped) = (0usize, 0usize);
    for bag in all_bags() {
        let Ok(b) = open_bag(&bag) else { continue };
        let Ok(full) = b
            .messages(&[])
            .and_then(|m| m.collect::<Result<Vec<_>, _>>())
        else {
            continue;
        };
        // Every other connection bare; once over all, once over a subset.
        let ids: Vec<u32> = b.connections().iter().map(|c| c.id).collect();
        let bare: Vec<u32> = ids.iter().copied().step_by(2).collect();
        let subset: Vec<u32> = ids.iter().copied().take(3).collect();
        for conns in [&[][..], &subset[..]] {
            let want: Vec<_> = full
                .iter()
                .filter(|m| conns.is_empty() || conns.contains(&m.conn))
                .map(|m| {
                    let data = if bare.contains(&m.conn) {
                        Vec::new()
                    } else {
                        m.data.clone()
                    };
                    (m.conn, m.log_time, m.index, data)
                })
                .collect();
            let got: Vec<_> = b
                .messages_bare(conns, &bare)
                .unwrap()
                .map(|m| m.map(|m| (m.conn, m.log_time, m.index, m.data)))
                .collect::<Result<_, _>>()
                .unwrap();
            assert_eq!(got, want, "{}: conns {conns:?}, bare {bare:?}", short(&bag));
            stripped += want.iter().filter(|m| bare.contains(&m.0)).count();
        }
        bags += 1;
    }
    println!("{bags} bags, {stripped} messages read bare");
    assert!(
        bags >= 20 && stripped > 1_000,
        "{bags} bags, {stripped} bare messages"
    );
}
