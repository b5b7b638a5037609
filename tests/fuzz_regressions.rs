//! The fuzz corpora (`fuzz/seeds/<target>/`, and `fuzz/corpus/<target>/`:
//! every input libFuzzer found new coverage with, merge-minimized), every
//! input a fuzz target ever crashed on (`fuzz/regressions/<target>/`) and
//! real files cut at many points, replayed through the fuzz targets' own bodies as ordinary tests:
//! a fixed parser stays fixed without anyone running libFuzzer.

#[path = "../fuzz/src/lib.rs"]
mod targets;

mod common;

use std::collections::BTreeMap;
use std::path::PathBuf;

use recordings::{BagFile, McapBag};

/// The plain files of `fuzz/<kind>/<target>/` (README excepted), sorted.
fn files(kind: &str, target: &str) -> Vec<PathBuf> {
    let dir = common::repo().join("fuzz").join(kind).join(target);
    let mut v: Vec<PathBuf> = match std::fs::read_dir(&dir) {
        Ok(rd) => rd
            .map(|e| e.unwrap().path())
            .filter(|p| p.is_file() && p.file_name().is_some_and(|n| n != "README.md"))
            .collect(),
        Err(_) => Vec::new(),
    };
    v.sort();
    v
}

/// `fuzz/manifest.txt`: `<seeds|corpus>/<target>/<file> <bytes>` per input.
fn corpus_manifest() -> BTreeMap<String, u64> {
    let text = std::fs::read_to_string(common::repo().join("fuzz/manifest.txt"))
        .expect("fuzz/manifest.txt");
    text.lines()
        .filter(|l| !l.trim().is_empty() && !l.starts_with('#'))
        .map(|l| {
            let (name, bytes) = l.rsplit_once(' ').expect("`<dir>/<target>/<file> <bytes>`");
            (name.to_string(), bytes.parse().expect("a byte count"))
        })
        .collect()
}

/// The committed seed corpora (`fuzz/seeds/`), the inputs libFuzzer found
/// new coverage with beyond them (`fuzz/corpus/`, merge-minimized) and every
/// saved crasher (`fuzz/regressions/`), replayed through the targets'
/// bodies. What is on disk must be exactly what `fuzz/manifest.txt` lists,
/// so an input lost in a checkout (or never committed) fails here instead
/// of silently replaying less.
#[test]
fn every_corpus_input_and_regression_replays() {
    let manifest = corpus_manifest();
    let mut on_disk = BTreeMap::new();
    let mut total: BTreeMap<&str, usize> = BTreeMap::new();
    for t in targets::TARGETS {
        let dir = common::repo().join("fuzz/regressions").join(t);
        assert!(dir.is_dir(), "{} missing", dir.display());
        let mut counts = Vec::new();
        for kind in ["seeds", "corpus", "regressions"] {
            let inputs = files(kind, t);
            for f in &inputs {
                let data = std::fs::read(f).unwrap();
                if kind != "regressions" {
                    let name = format!("{kind}/{t}/{}", f.file_name().unwrap().to_string_lossy());
                    on_disk.insert(name, data.len() as u64);
                }
                targets::run_target(t, &data);
            }
            *total.entry(kind).or_default() += inputs.len();
            counts.push(inputs.len());
        }
        assert!(counts[0] > 0, "fuzz/seeds/{t} is empty");
        println!(
            "{t:<9} {:>4} seeds, {:>4} corpus inputs, {:>2} regressions",
            counts[0], counts[1], counts[2]
        );
    }
    assert_eq!(
        on_disk, manifest,
        "fuzz/seeds + fuzz/corpus differ from fuzz/manifest.txt"
    );
    println!(
        "replayed {} seeds, {} corpus inputs, {} regressions",
        total["seeds"], total["corpus"], total["regressions"]
    );
}

/// Real files through the container targets, whole and cut at a few
/// points (the cuts land inside records, the common real-world damage).
#[test]
fn bundled_files_and_their_truncations_pass_the_container_targets() {
    let bags = common::repo().join("tests/data/bags");
    let cases: &[(&str, PathBuf)] = &[
        (
            "mcap",
            bags.join("generated/franka_mcap_zstd/franka_mcap_zstd.mcap"),
        ),
        (
            "mcap",
            bags.join("rosbag2/rosbag2_tests/resources/mcap/cdr_test/cdr_test_0.mcap"),
        ),
        ("ros1bag", bags.join("generated/franka_ros1.bag")),
        ("ros1bag", bags.join("ros1/example-lz4.bag")),
        ("ros1bag", bags.join("ros1/example-bz2.bag")),
        (
            "tfrecord",
            common::repo().join(
                "tests/data/rlds-bridge-debug/1.0.0/bridge_dataset-train.tfrecord-00000-of-00001",
            ),
        ),
    ];
    for (t, p) in cases {
        let b = std::fs::read(p).unwrap();
        for cut in [b.len(), b.len() - 1, b.len() * 2 / 3, b.len() / 3, 100, 8] {
            targets::run_target(t, &b[..cut.min(b.len())]);
        }
    }
    let m = std::fs::read(common::repo().join("tests/data/golden/action_chunks_v1/manifest.json"))
        .unwrap();
    for cut in [m.len(), m.len() / 2, 1] {
        targets::run_target("manifest", &m[..cut]);
    }
    targets::run_target(
        "manifest",
        b"{\"format\":\"vla-shards\",\"shards\":[{\"file\":\"../x\"}]}",
    );
}

/// Real messages (with their schema index in front, as the message
/// targets read them), whole and cut at every length.
#[test]
fn real_messages_and_their_prefixes_pass_the_message_targets() {
    let bags = common::repo().join("tests/data/bags");
    let sets = [
        (
            "cdr",
            targets::cdr_schemas(),
            vec![
                bags.join("generated/franka_mcap_zstd/franka_mcap_zstd.mcap"),
                bags.join("rosbag2/rosbag2_tests/resources/mcap/cdr_test/cdr_test_0.mcap"),
            ],
        ),
        (
            "ros1msg",
            targets::ros1_schemas(),
            vec![bags.join("generated/franka_ros1.bag")],
        ),
    ];
    for (t, schemas, files) in sets {
        assert!(schemas.len() >= 3, "{t}: {} schemas", schemas.len());
        let mut n = 0;
        for f in files {
            let bag: Box<dyn BagFile> = if t == "cdr" {
                Box::new(McapBag::open(&f).unwrap())
            } else {
                recordings::open_bag(&f).unwrap()
            };
            for c in bag.connections() {
                let name = recordings::msgdef::normalize_type_name(&c.msgtype);
                let pick = schemas.iter().position(|(s, _)| *s == name).unwrap() as u8;
                for m in bag.messages(&[c.id]).unwrap().take(3) {
                    let m = m.unwrap();
                    for cut in 0..=m.data.len() {
                        let mut input = vec![pick];
                        input.extend_from_slice(&m.data[..cut]);
                        targets::run_target(t, &input);
                    }
                    n += 1;
                }
            }
        }
        assert!(n > 0, "{t}: no messages");
    }
}

#[test]
fn definitions_of_real_types_pass_the_definition_target() {
    for (name, c) in targets::cdr_schemas().iter().chain(targets::ros1_schemas()) {
        let text = c.definition.clone().unwrap_or_default();
        let input = format!("{name}\n{text}");
        targets::run_target("msgdef", input.as_bytes());
        for cut in (0..input.len()).step_by(7) {
            targets::run_target("msgdef", &input.as_bytes()[..cut]);
        }
    }
}
