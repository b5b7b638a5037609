//! Schema fingerprints: a stable name for "the same columns with the same
//! types", so a reader can refuse a shard whose layout drifted from its
//! manifest and a later stage can check it was handed the record kind it
//! expects. The canonical text is ours, not arrow's `Debug` output, so an
//! arrow upgrade cannot change the fingerprint of an unchanged schema.

use arrow_schema::{DataType, Field, Schema};

fn canon_type(dt: &DataType, out: &mut String) {
    use DataType::*;
    match dt {
        Null => out.push_str("null"),
        Boolean => out.push_str("bool"),
        Int8 => out.push_str("i8"),
        Int16 => out.push_str("i16"),
        Int32 => out.push_str("i32"),
        Int64 => out.push_str("i64"),
        UInt8 => out.push_str("u8"),
        UInt16 => out.push_str("u16"),
        UInt32 => out.push_str("u32"),
        UInt64 => out.push_str("u64"),
        Float16 => out.push_str("f16"),
        Float32 => out.push_str("f32"),
        Float64 => out.push_str("f64"),
        Utf8 => out.push_str("utf8"),
        LargeUtf8 => out.push_str("large_utf8"),
        Binary => out.push_str("binary"),
        LargeBinary => out.push_str("large_binary"),
        List(f) => {
            out.push_str("list<");
            canon_field(f, out);
            out.push('>');
        }
        LargeList(f) => {
            out.push_str("large_list<");
            canon_field(f, out);
            out.push('>');
        }
        FixedSizeList(f, n) => {
            out.push_str(&format!("fixed_list[{n}]<"));
            canon_field(f, out);
            out.push('>');
        }
        Struct(fields) => {
            out.push_str("struct<");
            for (i, f) in fields.iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                canon_field(f, out);
            }
            out.push('>');
        }
        other => out.push_str(&format!("other:{other}")),
    }
}

fn canon_field(f: &Field, out: &mut String) {
    out.push_str(f.name());
    out.push(':');
    canon_type(f.data_type(), out);
    if f.is_nullable() {
        out.push('?');
    }
}

/// Canonical text of a schema (field names, types, nullability; metadata
/// ignored).
pub fn canonical_schema(schema: &Schema) -> String {
    let mut out = String::new();
    for (i, f) in schema.fields().iter().enumerate() {
        if i > 0 {
            out.push(';');
        }
        canon_field(f, &mut out);
    }
    out
}

/// `xxh3:<16 hex>` of the canonical schema text.
pub fn schema_fingerprint(schema: &Schema) -> String {
    format!(
        "xxh3:{}",
        crate::xxh3_hex(canonical_schema(schema).as_bytes())
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn fingerprint_tracks_types_not_metadata() {
        let a = Schema::new(vec![
            Field::new("x", DataType::Int64, false),
            Field::new(
                "v",
                DataType::FixedSizeList(Arc::new(Field::new("item", DataType::Float32, false)), 4),
                false,
            ),
        ]);
        let with_meta = a.clone().with_metadata(std::collections::HashMap::from([(
            "k".to_string(),
            "v".to_string(),
        )]));
        assert_eq!(schema_fingerprint(&a), schema_fingerprint(&with_meta));
        assert_eq!(canonical_schema(&a), "x:i64;v:fixed_list[4]<item:f32>");
        let b = Schema::new(vec![Field::new("x", DataType::Int32, false)]);
        assert_ne!(schema_fingerprint(&a), schema_fingerprint(&b));
    }
}
