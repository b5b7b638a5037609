use std::sync::Arc;

use arrow_array::{
    types::Float32Type, Array, FixedSizeListArray, Int64Array, RecordBatch, StringArray,
};
use arrow_schema::{DataType, Field, Schema, SchemaRef};
use shards::{
    schema_fingerprint, Manifest, OpenOptions, RecordKind, ShardDataset, ShardError, ShardLimits,
    ShardWriter,
};

fn schema() -> SchemaRef {
    Arc::new(Schema::new(vec![
        Field::new("id", DataType::Int64, false),
        Field::new("name", DataType::Utf8, false),
        Field::new(
            "v",
            DataType::FixedSizeList(Arc::new(Field::new("item", DataType::Float32, true)), 3),
            false,
        ),
    ]))
}

fn batch(start: i64, n: usize) -> RecordBatch {
    let ids: Vec<i64> = (start..start + n as i64).collect();
    let names: Vec<String> = ids.iter().map(|i| format!("row-{i}")).collect();
    let v = FixedSizeListArray::from_iter_primitive::<Float32Type, _, _>(
        ids.iter().map(|&i| {
            Some(vec![
                Some(i as f32),
                Some(i as f32 * 0.5),
                Some(-(i as f32)),
            ])
        }),
        3,
    );
    RecordBatch::try_new(
        schema(),
        vec![
            Arc::new(Int64Array::from(ids)),
            Arc::new(StringArray::from(names)),
            Arc::new(v),
        ],
    )
    .unwrap()
}

fn write_dataset(dir: &std::path::Path, rows: usize, limits: ShardLimits) -> Manifest {
    let mut w = ShardWriter::new(dir, "part", schema(), limits).unwrap();
    let mut start = 0;
    // Uneven batch sizes exercise splitting across row groups and shards.
    for &n in [7usize, 50, 1, 33, 109].iter().cycle() {
        let n = n.min(rows - start);
        if n == 0 {
            break;
        }
        w.write(&batch(start as i64, n)).unwrap();
        start += n;
    }
    assert_eq!(start, rows);
    let mut m = Manifest::new(RecordKind::ActionChunks, schema_fingerprint(&schema()));
    for s in w.finish().unwrap() {
        m.push_shard(s.file, s.rows, s.bytes, s.xxh3);
    }
    m.store(dir).unwrap();
    m
}

fn ids_of(b: &RecordBatch) -> Vec<i64> {
    b.column(0)
        .as_any()
        .downcast_ref::<Int64Array>()
        .unwrap()
        .values()
        .to_vec()
}

#[test]
fn shards_respect_limits_and_support_random_access() {
    let dir = tempfile::tempdir().unwrap();
    let limits = ShardLimits {
        max_rows: 40,
        row_group_rows: 16,
        ..ShardLimits::default()
    };
    let m = write_dataset(dir.path(), 200, limits);
    assert_eq!(m.total_rows, 200);
    assert_eq!(m.shards.len(), 5);
    assert!(m.shards.iter().all(|s| s.rows <= 40));
    let ds = ShardDataset::open_with(
        dir.path(),
        OpenOptions {
            verify: true,
            expect_kind: Some(RecordKind::ActionChunks),
        },
    )
    .unwrap();
    for row in [0u64, 15, 16, 39, 40, 41, 127, 199] {
        let b = ds.row(row).unwrap();
        assert_eq!(ids_of(&b), vec![row as i64], "row {row}");
    }
    let all: Vec<i64> = ds.iter().flat_map(|b| ids_of(&b.unwrap())).collect();
    assert_eq!(all, (0..200).collect::<Vec<_>>());
    let part: Vec<i64> = ds.range(33, 95).flat_map(|b| ids_of(&b.unwrap())).collect();
    assert_eq!(part, (33..95).collect::<Vec<_>>());
    assert!(matches!(
        ds.row(200),
        Err(ShardError::RowOutOfRange {
            row: 200,
            total: 200
        })
    ));
    // No temporaries survive a clean finish.
    let tmp = std::fs::read_dir(dir.path())
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .path()
                .extension()
                .is_some_and(|x| x == "tmp")
        })
        .count();
    assert_eq!(tmp, 0);
}

#[test]
fn byte_limit_closes_shards() {
    let dir = tempfile::tempdir().unwrap();
    let limits = ShardLimits {
        max_rows: 1_000_000,
        max_bytes: 4096,
        row_group_rows: 32,
        zstd_level: 1,
    };
    let m = write_dataset(dir.path(), 3000, limits);
    assert!(
        m.shards.len() > 1,
        "expected several shards, got {}",
        m.shards.len()
    );
    // Shards close only at row-group boundaries ...
    for s in &m.shards[..m.shards.len() - 1] {
        assert_eq!(s.rows % 32, 0, "{s:?}");
    }
    // ... and overshoot the limit by at most one row group plus the footer.
    for s in &m.shards {
        assert!(s.bytes < 3 * 4096, "{s:?}");
    }
}

#[test]
fn same_rows_same_bytes() {
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    let ma = write_dataset(a.path(), 200, ShardLimits::default());
    let mb = write_dataset(b.path(), 200, ShardLimits::default());
    assert_eq!(ma, mb);
    assert_eq!(
        std::fs::read(a.path().join("manifest.json")).unwrap(),
        std::fs::read(b.path().join("manifest.json")).unwrap()
    );
}

#[test]
fn flipped_byte_is_caught() {
    let dir = tempfile::tempdir().unwrap();
    let m = write_dataset(dir.path(), 200, ShardLimits::default());
    let path = dir.path().join(&m.shards[0].file);
    let mut bytes = std::fs::read(&path).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x01;
    std::fs::write(&path, &bytes).unwrap();
    let ds = ShardDataset::open(dir.path()).unwrap();
    let report = ds.verify();
    assert!(!report.ok());
    let msg = report.failures[0].to_string();
    assert!(msg.contains("checksum mismatch"), "{msg}");
    assert!(msg.contains(&m.shards[0].file), "{msg}");
    let err = ShardDataset::open_with(
        dir.path(),
        OpenOptions {
            verify: true,
            expect_kind: None,
        },
    )
    .err()
    .expect("verified open must fail");
    assert!(matches!(err, ShardError::Checksum { .. }));
}

#[test]
fn truncated_shard_and_wrong_kind_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let m = write_dataset(dir.path(), 50, ShardLimits::default());
    let ds = ShardDataset::open_with(
        dir.path(),
        OpenOptions {
            verify: false,
            expect_kind: Some(RecordKind::Vqa),
        },
    );
    assert!(ds.err().unwrap().to_string().contains("expected vqa"));
    let path = dir.path().join(&m.shards[0].file);
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() - 10]).unwrap();
    let report = ShardDataset::open(dir.path()).map(|d| d.verify());
    // Either the footer no longer parses or the size check fails; both name the file.
    let msg = match report {
        Err(e) => e.to_string(),
        Ok(r) => r.failures[0].to_string(),
    };
    assert!(msg.contains(&m.shards[0].file), "{msg}");
}

#[test]
fn mismatched_batch_schema_is_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let mut w = ShardWriter::new(dir.path(), "part", schema(), ShardLimits::default()).unwrap();
    let other = Arc::new(Schema::new(vec![Field::new("id", DataType::Int64, false)]));
    let b = RecordBatch::try_new(other, vec![Arc::new(Int64Array::from(vec![1i64]))]).unwrap();
    let err = w.write(&b).unwrap_err();
    assert!(err.to_string().contains("does not match"), "{err}");
    assert_eq!(batch(0, 3).column(2).len(), 3);
}
