//! Work units that are row ranges of an input dataset, each writing shards:
//! what `tokenize` (chunks -> codes) and `decode` (codes -> chunks) share.
//! One definition keeps their unit payloads and unit data in the same JSON
//! shape, which the job state on disk records and a resume reads back.

use jobs::{UnitFailure, UnitOutput, UnitSpec};
use serde::{Deserialize, Serialize};
use shards::WrittenShard;

use crate::chunk_data::row_ranges;

/// A unit's rows `start..end` of the input.
#[derive(Debug, Serialize, Deserialize)]
pub(crate) struct RowRange {
    pub start: u64,
    pub end: u64,
}

/// What a unit wrote, as the job state stores it.
#[derive(Debug, Serialize, Deserialize)]
struct UnitShards {
    shards: Vec<WrittenShard>,
}

/// One unit per `rows_per_unit` rows of `total`, labelled "`what` rows a-b".
pub(crate) fn plan(total: u64, rows_per_unit: u64, what: &str) -> Vec<UnitSpec> {
    row_ranges(total, rows_per_unit)
        .into_iter()
        .enumerate()
        .map(|(i, r)| UnitSpec {
            id: i as u32,
            label: format!("{what} rows {}-{}", r.start, r.end - 1),
            weight: r.end - r.start,
            payload: serde_json::to_value(RowRange {
                start: r.start,
                end: r.end,
            })
            .expect("payload serializes"),
        })
        .collect()
}

/// The row range a planned unit carries.
pub(crate) fn range_of(unit: &UnitSpec) -> Result<RowRange, UnitFailure> {
    unit.payload_as()
}

/// The output of a unit that wrote `written` (`rows` rows).
pub(crate) fn outputs(written: Vec<WrittenShard>, rows: u64) -> UnitOutput {
    let data = serde_json::to_value(UnitShards {
        shards: written.clone(),
    })
    .expect("unit data serializes");
    jobs::shard_unit_output(&written, rows, rows, data)
}
