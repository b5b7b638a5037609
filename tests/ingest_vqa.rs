//! `pipeline ingest-vqa` end to end: the Qwen3-VL demo, ERIQ, bad records.

mod common;

use std::path::{Path, PathBuf};

use arrow_array::{Array, BinaryArray, Int64Array, ListArray, StringArray, StructArray};
use common::*;

fn vqa_data() -> PathBuf {
    repo().join("tests/data/vqa")
}

#[derive(Debug)]
struct Image {
    path: String,
    bytes: i64,
    xxh3: String,
    data: Option<Vec<u8>>,
}

#[derive(Debug)]
struct Row {
    source: String,
    category: String,
    file: String,
    record_index: i64,
    id: String,
    conversation: Vec<(String, String)>,
    images: Vec<Image>,
    answer: Option<String>,
}

fn col<'a, T: 'static>(s: &'a StructArray, name: &str) -> &'a T {
    s.column_by_name(name)
        .unwrap()
        .as_any()
        .downcast_ref::<T>()
        .unwrap()
}

fn rows(dir: &Path) -> Vec<Row> {
    let ds = shards::ShardDataset::open(dir).unwrap();
    let mut out = Vec::new();
    for b in ds.iter() {
        let b: StructArray = b.unwrap().into();
        let conv = col::<ListArray>(&b, "conversation");
        let imgs = col::<ListArray>(&b, "images");
        let answer = col::<StringArray>(&b, "answer");
        for i in 0..b.len() {
            let c = conv.value(i);
            let c = c.as_any().downcast_ref::<StructArray>().unwrap();
            let im = imgs.value(i);
            let im = im.as_any().downcast_ref::<StructArray>().unwrap();
            let data = col::<BinaryArray>(im, "data");
            out.push(Row {
                source: col::<StringArray>(&b, "source").value(i).into(),
                category: col::<StringArray>(&b, "category").value(i).into(),
                file: col::<StringArray>(&b, "file").value(i).into(),
                record_index: col::<Int64Array>(&b, "record_index").value(i),
                id: col::<StringArray>(&b, "id").value(i).into(),
                conversation: (0..c.len())
                    .map(|j| {
                        (
                            col::<StringArray>(c, "role").value(j).into(),
                            col::<StringArray>(c, "text").value(j).into(),
                        )
                    })
                    .collect(),
                images: (0..im.len())
                    .map(|j| Image {
                        path: col::<StringArray>(im, "path").value(j).into(),
                        bytes: col::<Int64Array>(im, "bytes").value(j),
                        xxh3: col::<StringArray>(im, "xxh3").value(j).into(),
                        data: (!data.is_null(j)).then(|| data.value(j).to_vec()),
                    })
                    .collect(),
                answer: (!answer.is_null(i)).then(|| answer.value(i).into()),
            });
        }
    }
    out
}

fn ingest_vqa(cfg: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    job_command("ingest-vqa", cfg, out, extra)
}

/// A config with `data_root` and `[[files]]` entries `(path, format,
/// source, category, extra lines)`.
fn write_config(dir: &Path, root: &Path, files: &[(&Path, &str, &str, &str, &str)]) -> PathBuf {
    let mut s = format!("data_root = {:?}\n", root.to_str().unwrap());
    for (p, fmt, src, cat, extra) in files {
        s.push_str(&format!(
            "\n[[files]]\npath = {:?}\nformat = \"{fmt}\"\nsource = \"{src}\"\ncategory = \"{cat}\"\n{extra}\n",
            p.to_str().unwrap()
        ));
    }
    let p = dir.join("vqa.toml");
    std::fs::write(&p, s).unwrap();
    p
}

fn attrs(dir: &Path) -> shards::Manifest {
    shards::Manifest::load(dir).unwrap()
}

/// The image paths of a LLaVA-form record (string or list).
fn record_images(r: &serde_json::Value) -> Vec<String> {
    match &r["image"] {
        serde_json::Value::String(s) => vec![s.clone()],
        serde_json::Value::Array(a) => a.iter().map(|x| x.as_str().unwrap().into()).collect(),
        _ => vec![],
    }
}

#[test]
fn qwen_demo_ingests_with_image_references() {
    let t = tempfile::tempdir().unwrap();
    let demo = vqa_data().join("demo");
    let cfg = write_config(
        t.path(),
        &vqa_data(),
        &[
            (
                &demo.join("single_images.json"),
                "llava",
                "qwen_demo",
                "general",
                "",
            ),
            (
                &demo.join("video.json"),
                "llava",
                "qwen_video",
                "general",
                "",
            ),
        ],
    );
    let out = t.path().join("ds");
    let o = ingest_vqa(&cfg, &out, &["--workers", "1"]);
    assert!(o.status.success(), "{}", text(&o));

    let json: Vec<serde_json::Value> =
        serde_json::from_slice(&std::fs::read(demo.join("single_images.json")).unwrap()).unwrap();
    let videos: Vec<serde_json::Value> =
        serde_json::from_slice(&std::fs::read(demo.join("video.json")).unwrap()).unwrap();
    let m = attrs(&out);
    assert_eq!(m.kind, shards::RecordKind::Vqa);
    // Every image record is valid; the video records are not supported.
    assert_eq!(m.total_rows, json.len() as u64);
    assert_eq!(m.attrs["records"], json.len());
    assert_eq!(m.attrs["skipped"], videos.len());
    let bad: Vec<&str> = m.attrs["bad_records"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    assert_eq!(bad.len(), videos.len());
    for (i, b) in bad.iter().enumerate() {
        assert!(
            b.starts_with(&format!("demo/video.json: record {i}: ")) && b.contains("video"),
            "{b}"
        );
    }
    assert_eq!(m.attrs["sources"]["qwen_demo"]["records"], json.len());
    assert_eq!(m.attrs["sources"]["qwen_video"]["skipped"], videos.len());
    let paths: Vec<&str> = m
        .provenance
        .inputs
        .iter()
        .map(|i| i.path.as_str())
        .collect();
    assert_eq!(
        paths,
        [
            "qwen_demo/demo/single_images.json",
            "qwen_video/demo/video.json"
        ]
    );
    let json_bytes = std::fs::read(demo.join("single_images.json")).unwrap();
    assert_eq!(m.provenance.inputs[0].xxh3, shards::xxh3_hex(&json_bytes));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        stdout.contains("SKIPPED demo/video.json: record 0"),
        "{stdout}"
    );

    let rows = rows(&out);
    assert_eq!(rows.len(), json.len());
    for (i, (r, j)) in rows.iter().zip(&json).enumerate() {
        assert_eq!(r.source, "qwen_demo");
        assert_eq!(r.category, "general");
        assert_eq!(r.file, "demo/single_images.json");
        assert_eq!(r.record_index, i as i64);
        assert_eq!(r.id, format!("demo/single_images.json:{i}"));
        assert_eq!(r.answer, None);
        let turns = j["conversations"].as_array().unwrap();
        assert_eq!(r.conversation.len(), turns.len());
        for (k, ((role, text), t)) in r.conversation.iter().zip(turns).enumerate() {
            assert_eq!(role, if k % 2 == 0 { "user" } else { "assistant" });
            assert_eq!(text, t["value"].as_str().unwrap());
        }
        let want = record_images(j);
        assert_eq!(r.images.len(), want.len());
        for (im, p) in r.images.iter().zip(&want) {
            // Size and checksum computed here, independently of the ingest.
            let bytes = std::fs::read(vqa_data().join(p)).unwrap();
            assert_eq!(&im.path, p);
            assert_eq!(im.bytes, bytes.len() as i64);
            assert_eq!(
                im.xxh3,
                format!("{:016x}", xxhash_rust::xxh3::xxh3_64(&bytes)),
                "image {p}"
            );
            assert!(im.data.is_none(), "embed_images defaults to false");
        }
    }

    let v = run(&["shards", "verify", out.to_str().unwrap()]);
    assert!(v.status.success(), "{}", text(&v));
}

#[test]
fn demo_config_parses() {
    let cfg = ingest::VqaConfig::load(&repo().join("configs/vqa-demo.toml")).unwrap();
    assert_eq!(cfg.files.len(), 1);
    assert_eq!(cfg.files[0].format, ingest::VqaFormat::Llava);
}

/// A data root with two placeholder images (and one file just outside it),
/// plus a JSONL file mixing good and bad records.
fn bad_fixture(dir: &Path) -> (PathBuf, PathBuf) {
    let root = dir.join("root");
    std::fs::create_dir_all(root.join("img")).unwrap();
    std::fs::write(root.join("img/a.png"), b"placeholder a").unwrap();
    std::fs::write(root.join("img/b.png"), b"placeholder bb").unwrap();
    std::fs::write(dir.join("outside.png"), b"outside the root").unwrap();
    let rec = |images: &str, q: &str, a: &str| {
        format!(
            r#"{{"image": {images}, "conversations": [{{"from": "human", "value": "{q}"}}, {{"from": "gpt", "value": "{a}"}}]}}"#
        )
    };
    let lines = [
        rec(r#""img/a.png""#, "<image>\\nwhat?", "ok"), // 0 good
        rec(r#"["img/a.png", "img/b.png"]"#, "<image>\\nwhat?", "x"), // 1 tag/image mismatch
        rec(r#""img/missing.png""#, "<image>\\nwhat?", "x"), // 2 missing image
        rec(r#""../outside.png""#, "<image>\\nwhat?", "x"), // 3 escapes the root
        rec(r#""img/a.png""#, "<image>\\nwhat?", "see <image>"), // 4 <image> in answer
        rec(r#"["img/a.png", "img/b.png"]"#, "<image><image>both", "ok"), // 5 good
        format!("{:?}", "not a record"),                // 6 not an object
        rec(
            &format!("{:?}", dir.join("outside.png").to_str().unwrap()),
            "<image>",
            "x",
        ), // 7 absolute path
    ];
    let file = dir.join("mixed.jsonl");
    std::fs::write(&file, lines.join("\n") + "\n").unwrap();
    (root, file)
}

#[test]
fn bad_records_are_skipped_and_reported_with_file_and_index() {
    let t = tempfile::tempdir().unwrap();
    let (root, file) = bad_fixture(t.path());
    let cfg = write_config(t.path(), &root, &[(&file, "llava", "mixed", "general", "")]);
    let out = t.path().join("ds");
    let o = ingest_vqa(&cfg, &out, &[]);
    assert!(o.status.success(), "{}", text(&o));
    let m = attrs(&out);
    assert_eq!(m.total_rows, 2);
    assert_eq!(m.attrs["records"], 2);
    assert_eq!(m.attrs["skipped"], 6);
    let bad: Vec<String> = m.attrs["bad_records"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap().to_string())
        .collect();
    // The file sits outside data_root: it is named by its file name.
    let expect = [
        (1, "1 <image> tags in the user turns but 2 images"),
        (2, "not found under data_root"),
        (3, "escapes data_root"),
        (4, "answer contains <image>"),
        (6, "not a JSON object"),
        (7, "is absolute"),
    ];
    assert_eq!(bad.len(), expect.len(), "{bad:?}");
    for (b, (i, reason)) in bad.iter().zip(expect) {
        assert!(
            b.starts_with(&format!("mixed.jsonl: record {i}: ")) && b.contains(reason),
            "{b} (want record {i}: {reason})"
        );
    }
    let rows = rows(&out);
    assert_eq!(
        rows.iter().map(|r| r.record_index).collect::<Vec<_>>(),
        [0, 5]
    );
    assert_eq!(rows[1].images.len(), 2);
    assert_eq!(rows[1].images[1].bytes, 14);
    let out_text = String::from_utf8_lossy(&o.stdout);
    assert!(out_text.contains("6 bad records skipped"), "{out_text}");
}

#[test]
fn on_bad_record_fail_fails_the_unit_with_exit_2() {
    let t = tempfile::tempdir().unwrap();
    let (root, file) = bad_fixture(t.path());
    let good = t.path().join("good.jsonl");
    std::fs::write(
        &good,
        r#"{"id": "g0", "image": "img/a.png", "conversations": [{"from": "human", "value": "<image>q"}, {"from": "gpt", "value": "a"}]}"#,
    )
    .unwrap();
    let cfg = write_config(
        t.path(),
        &root,
        &[
            (
                &good,
                "llava",
                "good",
                "general",
                "on_bad_record = \"fail\"",
            ),
            (
                &file,
                "llava",
                "mixed",
                "general",
                "on_bad_record = \"fail\"",
            ),
        ],
    );
    let out = t.path().join("ds");
    let o = ingest_vqa(&cfg, &out, &[]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        stdout.contains("mixed.jsonl: record 1: 1 <image> tags"),
        "{stdout}"
    );
    let m = attrs(&out);
    assert_eq!(m.total_rows, 1);
    assert_eq!(m.attrs["failed_units"].as_array().unwrap().len(), 1);
    assert_eq!(m.attrs["failed_units"][0]["unit"], 1);
    assert_eq!(rows(&out)[0].id, "g0");
}

/// ERIQ images are not public: placeholder files (the path as content)
/// are created for them in the test's temporary data root only.
fn eriq_root(dir: &Path) -> PathBuf {
    let root = dir.join("eriq-images");
    let json: Vec<serde_json::Value> =
        serde_json::from_slice(&std::fs::read(vqa_data().join("eriq/example.json")).unwrap())
            .unwrap();
    for r in &json {
        for p in record_images(r) {
            let f = root.join(&p);
            std::fs::create_dir_all(f.parent().unwrap()).unwrap();
            std::fs::write(&f, p.as_bytes()).unwrap();
        }
    }
    root
}

#[test]
fn eriq_records_keep_id_and_answer_and_embed_images() {
    let t = tempfile::tempdir().unwrap();
    let root = eriq_root(t.path());
    let file = vqa_data().join("eriq/example.json");
    let cfg = write_config(
        t.path(),
        &root,
        &[(&file, "eriq", "eriq", "embodied", "embed_images = true")],
    );
    let out = t.path().join("ds");
    let o = ingest_vqa(&cfg, &out, &[]);
    assert!(o.status.success(), "{}", text(&o));
    let json: Vec<serde_json::Value> =
        serde_json::from_slice(&std::fs::read(&file).unwrap()).unwrap();
    let rows = rows(&out);
    assert_eq!(rows.len(), json.len());
    assert_eq!(attrs(&out).attrs["skipped"], 0);
    for (r, j) in rows.iter().zip(&json) {
        assert_eq!(r.category, "embodied");
        assert_eq!(r.id, j["id"].as_str().unwrap());
        assert_eq!(r.answer.as_deref(), j["gt_answer"].as_str());
        let want = record_images(j);
        assert_eq!(r.images.len(), want.len());
        for (im, p) in r.images.iter().zip(&want) {
            assert_eq!(im.data.as_deref(), Some(p.as_bytes()));
            assert_eq!(im.bytes, p.len() as i64);
        }
    }
}

#[test]
fn eriq_without_images_reports_every_missing_image() {
    let t = tempfile::tempdir().unwrap();
    let empty = t.path().join("empty-root");
    std::fs::create_dir_all(&empty).unwrap();
    let file = vqa_data().join("eriq/example.json");
    let cfg = write_config(t.path(), &empty, &[(&file, "eriq", "eriq", "embodied", "")]);
    let out = t.path().join("ds");
    let o = ingest_vqa(&cfg, &out, &[]);
    assert!(o.status.success(), "{}", text(&o));
    let m = attrs(&out);
    assert_eq!(m.total_rows, 0);
    let bad = m.attrs["bad_records"].as_array().unwrap();
    assert_eq!(m.attrs["skipped"], bad.len());
    assert!(!bad.is_empty());
    for (i, b) in bad.iter().enumerate() {
        let b = b.as_str().unwrap();
        assert!(
            b.starts_with(&format!("example.json: record {i}: ")) && b.contains("not found"),
            "{b}"
        );
    }
}

#[test]
fn one_and_two_workers_give_identical_bytes() {
    let t = tempfile::tempdir().unwrap();
    let (root, file) = bad_fixture(t.path());
    let eriq = eriq_root(&root);
    // The ERIQ images sit under root/eriq-images; refer to them from there.
    let eriq_json = t.path().join("eriq.json");
    let text_json = std::fs::read_to_string(vqa_data().join("eriq/example.json")).unwrap();
    let prefix = format!("{}/", eriq.file_name().unwrap().to_str().unwrap());
    let mut json: Vec<serde_json::Value> = serde_json::from_str(&text_json).unwrap();
    for r in &mut json {
        for p in r["image"].as_array_mut().unwrap() {
            *p = serde_json::Value::String(format!("{prefix}{}", p.as_str().unwrap()));
        }
    }
    std::fs::write(&eriq_json, serde_json::to_vec(&json).unwrap()).unwrap();
    let sharegpt = t.path().join("sharegpt.json");
    std::fs::write(
        &sharegpt,
        r#"[{"images": ["img/b.png"], "messages": [{"role": "user", "content": "<image>describe"}, {"role": "assistant", "content": "a picture"}, {"role": "user", "content": "more?"}, {"role": "assistant", "content": "no"}]}]"#,
    )
    .unwrap();
    let cfg = write_config(
        t.path(),
        &root,
        &[
            (&file, "llava", "mixed", "general", ""),
            (
                &eriq_json,
                "eriq",
                "eriq",
                "embodied",
                "embed_images = true",
            ),
            (&sharegpt, "sharegpt", "sg", "general", ""),
        ],
    );
    let a = t.path().join("w1");
    let b = t.path().join("w2");
    let oa = ingest_vqa(&cfg, &a, &["--workers", "1"]);
    assert!(oa.status.success(), "{}", text(&oa));
    let ob = ingest_vqa(&cfg, &b, &["--workers", "2"]);
    assert!(ob.status.success(), "{}", text(&ob));
    assert_same_dataset(&a, &b);
    let m = attrs(&a);
    assert_eq!(m.total_rows, 2 + json.len() as u64 + 1);
    assert_eq!(m.shards.len(), 3);
    let rows = rows(&a);
    let sg = rows.last().unwrap();
    assert_eq!(sg.source, "sg");
    assert_eq!(sg.conversation.len(), 4);
    assert_eq!(sg.conversation[3], ("assistant".into(), "no".into()));
}

#[test]
fn config_errors_name_the_field() {
    let t = tempfile::tempdir().unwrap();
    let (root, file) = bad_fixture(t.path());
    let cfg = write_config(
        t.path(),
        &root,
        &[(&file, "llava", "bad tag", "general", "")],
    );
    let o = ingest_vqa(&cfg, &t.path().join("ds"), &[]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(text(&o).contains("files[0].source"), "{}", text(&o));

    let cfg = write_config(
        t.path(),
        &root,
        &[(&file, "llava", "ok", "general", "colour = 1")],
    );
    let o = ingest_vqa(&cfg, &t.path().join("ds"), &[]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(text(&o).contains("colour"), "{}", text(&o));

    let cfg = write_config(
        t.path(),
        &t.path().join("nope"),
        &[(&file, "llava", "ok", "general", "")],
    );
    let o = ingest_vqa(&cfg, &t.path().join("ds"), &[]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(text(&o).contains("data_root"), "{}", text(&o));
}
