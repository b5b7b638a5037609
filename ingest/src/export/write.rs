//! The Parquet files of an export, with LeRobot v3.0's columns and types:
//! the frames (`data/`), one row per episode (`meta/episodes/`) and the
//! task table (`meta/tasks.parquet`). Snappy, as LeRobot writes them; a
//! data file holds one row group per episode.

use std::path::Path;
use std::sync::Arc;

use arrow_array::builder::{Float64Builder, Int64Builder, ListBuilder, StringBuilder};
use arrow_array::{
    ArrayRef, FixedSizeListArray, Float32Array, Float64Array, Int64Array, RecordBatch, StringArray,
};
use arrow_schema::{DataType, Field, Schema, SchemaRef};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde_json::{json, Value};

use super::frames::EpisodeRows;
use super::meta::Ordered;
use super::stats::{Stats, QUANTILES};
use super::videos::VideoSpan;
use crate::IngestError;

fn element(t: DataType) -> Arc<Field> {
    Arc::new(Field::new("element", t, true))
}

fn vector_type(dim: usize) -> DataType {
    DataType::FixedSizeList(element(DataType::Float32), dim as i32)
}

/// The frame table's schema, with the `huggingface` features metadata
/// `datasets` restores the types from.
pub(crate) fn data_schema(action_dim: usize, state_dim: usize) -> SchemaRef {
    let mut fields = vec![Field::new("action", vector_type(action_dim), true)];
    let mut hf = vec![("action".to_string(), hf_list(action_dim))];
    if state_dim > 0 {
        fields.push(Field::new(
            "observation.state",
            vector_type(state_dim),
            true,
        ));
        hf.push(("observation.state".into(), hf_list(state_dim)));
    }
    fields.push(Field::new("timestamp", DataType::Float32, true));
    hf.push((
        "timestamp".into(),
        json!({"dtype": "float32", "_type": "Value"}),
    ));
    for name in ["frame_index", "episode_index", "index", "task_index"] {
        fields.push(Field::new(name, DataType::Int64, true));
        hf.push((name.into(), json!({"dtype": "int64", "_type": "Value"})));
    }
    let meta = serde_json::to_string(&json!({"info": {"features": Ordered(hf)}}))
        .expect("JSON serializes");
    Arc::new(
        Schema::new(fields).with_metadata(std::collections::HashMap::from([(
            "huggingface".to_string(),
            meta,
        )])),
    )
}

fn hf_list(dim: usize) -> Value {
    json!({"feature": {"dtype": "float32", "_type": "Value"}, "length": dim, "_type": "List"})
}

fn vectors(values: &[f32], dim: usize) -> ArrayRef {
    let child = Arc::new(Float32Array::from(values.to_vec()));
    Arc::new(FixedSizeListArray::new(
        element(DataType::Float32),
        dim as i32,
        child,
        None,
    ))
}

/// One episode's rows: exported episode `index`, first global index `from`.
pub(crate) fn episode_batch(
    schema: &SchemaRef,
    ep: &EpisodeRows,
    index: i64,
    from: i64,
    dims: (usize, usize),
) -> Result<RecordBatch, IngestError> {
    let n = ep.len() as i64;
    let mut cols: Vec<ArrayRef> = vec![vectors(&ep.action, dims.0)];
    if dims.1 > 0 {
        cols.push(vectors(&ep.state, dims.1));
    }
    cols.push(Arc::new(Float32Array::from(ep.timestamps.clone())));
    cols.push(Arc::new(Int64Array::from_iter_values(0..n)));
    cols.push(Arc::new(Int64Array::from(vec![index; n as usize])));
    cols.push(Arc::new(Int64Array::from_iter_values(from..from + n)));
    cols.push(Arc::new(Int64Array::from(ep.task.clone())));
    RecordBatch::try_new(schema.clone(), cols)
        .map_err(|e| IngestError::meta(&ep.file, format!("episode {}: {e}", ep.source_index)))
}

/// Write `batches` to `path`, one row group each.
pub(crate) fn write_parquet(
    path: &Path,
    schema: &SchemaRef,
    batches: &[RecordBatch],
) -> Result<(), IngestError> {
    let pq = |e| IngestError::Parquet {
        path: path.to_path_buf(),
        source: e,
    };
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| IngestError::io(dir, e))?;
    }
    let file = std::fs::File::create(path).map_err(|e| IngestError::io(path, e))?;
    let props = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .set_max_row_group_row_count(Some(usize::MAX))
        .build();
    let mut w = ArrowWriter::try_new(file, schema.clone(), Some(props)).map_err(pq)?;
    for b in batches {
        w.write(b).map_err(pq)?;
        w.flush().map_err(pq)?;
    }
    w.close().map_err(pq)?;
    Ok(())
}

/// One row of `meta/episodes/`.
pub(crate) struct EpisodeMeta<'a> {
    pub index: i64,
    pub tasks: &'a [String],
    pub length: i64,
    pub data: (i64, i64),
    pub rows: (i64, i64),
    /// Per camera, in feature order.
    pub videos: Vec<&'a VideoSpan>,
    /// Per feature, in feature order.
    pub stats: Vec<Stats>,
    pub meta: (i64, i64),
}

/// A column under construction: its field and values.
struct Col(Field, ArrayRef);

fn int_col(name: &str, v: impl Iterator<Item = i64>) -> Col {
    Col(
        Field::new(name, DataType::Int64, true),
        Arc::new(Int64Array::from_iter_values(v)),
    )
}

fn list_col(name: &str, rows: impl Iterator<Item = Vec<f64>>, integer: bool) -> Col {
    if integer {
        let mut b = ListBuilder::new(Int64Builder::new()).with_field(element(DataType::Int64));
        for r in rows {
            b.append_value(r.into_iter().map(|x| Some(x as i64)));
        }
        return Col(
            Field::new(name, DataType::List(element(DataType::Int64)), true),
            Arc::new(b.finish()),
        );
    }
    let mut b = ListBuilder::new(Float64Builder::new()).with_field(element(DataType::Float64));
    for r in rows {
        b.append_value(r.into_iter().map(Some));
    }
    Col(
        Field::new(name, DataType::List(element(DataType::Float64)), true),
        Arc::new(b.finish()),
    )
}

/// The `meta/episodes/` table: `features` names the stats columns,
/// `cameras` the video columns.
pub(crate) fn episodes_batch(
    rows: &[EpisodeMeta],
    cameras: &[String],
    features: &[String],
) -> Result<RecordBatch, IngestError> {
    let mut cols = vec![int_col("episode_index", rows.iter().map(|r| r.index))];
    let mut tasks = ListBuilder::new(StringBuilder::new()).with_field(element(DataType::Utf8));
    for r in rows {
        tasks.append_value(r.tasks.iter().map(Some));
    }
    cols.push(Col(
        Field::new("tasks", DataType::List(element(DataType::Utf8)), true),
        Arc::new(tasks.finish()),
    ));
    cols.push(int_col("length", rows.iter().map(|r| r.length)));
    cols.push(int_col("data/chunk_index", rows.iter().map(|r| r.data.0)));
    cols.push(int_col("data/file_index", rows.iter().map(|r| r.data.1)));
    cols.push(int_col("dataset_from_index", rows.iter().map(|r| r.rows.0)));
    cols.push(int_col("dataset_to_index", rows.iter().map(|r| r.rows.1)));
    for (i, key) in cameras.iter().enumerate() {
        cols.extend(video_cols(rows, i, key));
    }
    for (i, f) in features.iter().enumerate() {
        cols.extend(stats_cols(rows, i, f));
    }
    cols.push(int_col(
        "meta/episodes/chunk_index",
        rows.iter().map(|r| r.meta.0),
    ));
    cols.push(int_col(
        "meta/episodes/file_index",
        rows.iter().map(|r| r.meta.1),
    ));
    let (fields, arrays): (Vec<Field>, Vec<ArrayRef>) =
        cols.into_iter().map(|c| (c.0, c.1)).unzip();
    RecordBatch::try_new(Arc::new(Schema::new(fields)), arrays)
        .map_err(|e| IngestError::meta("meta/episodes", e.to_string()))
}

fn video_cols(rows: &[EpisodeMeta], cam: usize, key: &str) -> Vec<Col> {
    let span = |r: &EpisodeMeta| r.videos[cam].clone();
    let float = |name: String, f: &dyn Fn(&VideoSpan) -> f64| {
        Col(
            Field::new(name, DataType::Float64, true),
            Arc::new(Float64Array::from_iter_values(
                rows.iter().map(|r| f(&span(r))),
            )),
        )
    };
    vec![
        int_col(
            &format!("videos/{key}/chunk_index"),
            rows.iter().map(|r| span(r).chunk),
        ),
        int_col(
            &format!("videos/{key}/file_index"),
            rows.iter().map(|r| span(r).file),
        ),
        float(format!("videos/{key}/from_timestamp"), &|s| s.from),
        float(format!("videos/{key}/to_timestamp"), &|s| s.to),
    ]
}

fn stats_cols(rows: &[EpisodeMeta], feature: usize, name: &str) -> Vec<Col> {
    let integer = rows.first().is_some_and(|r| r.stats[feature].integer);
    let col = |stat: &str, f: &dyn Fn(&Stats) -> Vec<f64>, int: bool| {
        let values = rows.iter().map(|r| f(&r.stats[feature]));
        list_col(&format!("stats/{name}/{stat}"), values, int)
    };
    let mut out = vec![
        col("min", &|s| s.min.clone(), integer),
        col("max", &|s| s.max.clone(), integer),
        col("mean", &|s| s.mean.clone(), false),
        col("std", &|s| s.std.clone(), false),
        col("count", &|s| vec![s.count as f64], true),
    ];
    for (i, (q, _)) in QUANTILES.iter().enumerate() {
        out.push(col(q, &|s| s.quantiles[i].clone(), false));
    }
    out
}

/// `meta/tasks.parquet` as pandas writes a task-indexed frame: the task
/// text in `__index_level_0__`, with the pandas metadata that makes it
/// the index again.
pub(crate) fn tasks_batch(tasks: &[String]) -> Result<(SchemaRef, RecordBatch), IngestError> {
    let pandas = json!({
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
            {"name": null, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
        ],
        "attributes": {},
        "creator": {"library": "pipeline", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.3.3"
    });
    let schema = Arc::new(
        Schema::new(vec![
            Field::new("task_index", DataType::Int64, true),
            Field::new("__index_level_0__", DataType::Utf8, true),
        ])
        .with_metadata(std::collections::HashMap::from([(
            "pandas".to_string(),
            pandas.to_string(),
        )])),
    );
    let batch = RecordBatch::try_new(
        schema.clone(),
        vec![
            Arc::new(Int64Array::from_iter_values(0..tasks.len() as i64)),
            Arc::new(StringArray::from_iter_values(tasks)),
        ],
    )
    .map_err(|e| IngestError::meta("meta/tasks.parquet", e.to_string()))?;
    Ok((schema, batch))
}
