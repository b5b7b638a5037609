//! The manifest: the single source of truth about a dataset.
//!
//! Readers never list the directory; they trust only what the manifest names,
//! and they check each named file's size and checksum against it. That is what
//! makes "write shards, then write the manifest last" a commit protocol.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::{fsio, ShardError};

pub const FORMAT_NAME: &str = "vla-shards";
pub const FORMAT_VERSION: u32 = 1;
pub const MANIFEST_FILE: &str = "manifest.json";

/// What one row of the dataset is. New kinds are added as stages land; the
/// reader refuses kinds it does not know rather than misreading them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RecordKind {
    ActionChunks,
    ActionCodes,
    /// Action codes decoded back to chunks (`pipeline decode`).
    DecodedActions,
    Vqa,
    MixedSamples,
    /// A stream's samples tokenized and packed to a sequence length
    /// (`pipeline pack`).
    PackedSequences,
    /// Referenced video frames decoded to JPEG (`pipeline frames`).
    Images,
}

impl std::fmt::Display for RecordKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let s = match self {
            RecordKind::ActionChunks => "action_chunks",
            RecordKind::ActionCodes => "action_codes",
            RecordKind::DecodedActions => "decoded_actions",
            RecordKind::Vqa => "vqa",
            RecordKind::MixedSamples => "mixed_samples",
            RecordKind::PackedSequences => "packed_sequences",
            RecordKind::Images => "images",
        };
        f.write_str(s)
    }
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ShardEntry {
    /// File name relative to the dataset directory (no separators, no `..`).
    pub file: String,
    pub rows: u64,
    pub bytes: u64,
    /// xxh3-64 of the whole file, 16 lowercase hex digits.
    pub xxh3: String,
    /// Global index of this shard's first row.
    pub row_offset: u64,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InputFile {
    pub path: String,
    pub bytes: u64,
    pub xxh3: String,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct Provenance {
    /// `pipeline <version>`.
    pub tool: String,
    /// xxh3 of the canonical JSON of the job config that produced the data.
    pub config_hash: String,
    pub inputs: Vec<InputFile>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    pub kind: RecordKind,
    pub schema_fingerprint: String,
    pub total_rows: u64,
    pub shards: Vec<ShardEntry>,
    /// Kind-specific facts (horizon, slot table, stats file, ...): see FORMAT.md.
    pub attrs: BTreeMap<String, serde_json::Value>,
    pub provenance: Provenance,
}

/// Shard names are plain file names: a manifest can never make a reader
/// open something outside the dataset directory.
pub fn check_shard_name(name: &str) -> Result<(), String> {
    if name.is_empty()
        || name.contains('/')
        || name.contains('\\')
        || name == "."
        || name == ".."
        || name.starts_with('.')
        || name.contains('\0')
    {
        return Err(format!(
            "shard file name {name:?} must be a plain file name inside the dataset directory"
        ));
    }
    Ok(())
}

impl Manifest {
    pub fn new(kind: RecordKind, schema_fingerprint: String) -> Self {
        Manifest {
            format: FORMAT_NAME.to_string(),
            version: FORMAT_VERSION,
            kind,
            schema_fingerprint,
            total_rows: 0,
            shards: Vec::new(),
            attrs: BTreeMap::new(),
            provenance: Provenance::default(),
        }
    }

    /// Append shards in order, assigning global row offsets.
    pub fn push_shard(&mut self, file: String, rows: u64, bytes: u64, xxh3: String) {
        self.shards.push(ShardEntry {
            file,
            rows,
            bytes,
            xxh3,
            row_offset: self.total_rows,
        });
        self.total_rows += rows;
    }

    /// Append shards a writer published, in order.
    pub fn push_shards(&mut self, written: impl IntoIterator<Item = crate::WrittenShard>) {
        for w in written {
            self.push_shard(w.file, w.rows, w.bytes, w.xxh3);
        }
    }

    /// Structural checks that need no file access.
    pub fn validate(&self, path: &Path) -> Result<(), ShardError> {
        let bad = |reason: String| ShardError::Manifest {
            path: path.to_path_buf(),
            reason,
        };
        if self.format != FORMAT_NAME {
            return Err(bad(format!(
                "format is {:?}, expected {FORMAT_NAME:?}",
                self.format
            )));
        }
        if self.version != FORMAT_VERSION {
            return Err(bad(format!(
                "format version {} is not supported (this build reads version {FORMAT_VERSION})",
                self.version
            )));
        }
        let mut offset = 0u64;
        let mut seen = std::collections::BTreeSet::new();
        for (i, s) in self.shards.iter().enumerate() {
            check_shard_name(&s.file).map_err(|r| bad(format!("shards[{i}]: {r}")))?;
            if !seen.insert(s.file.as_str()) {
                return Err(bad(format!("shards[{i}]: {:?} listed twice", s.file)));
            }
            if s.row_offset != offset {
                return Err(bad(format!(
                    "shards[{i}] ({}): row_offset {} but the rows before it sum to {offset}",
                    s.file, s.row_offset
                )));
            }
            if s.xxh3.len() != 16 || !s.xxh3.bytes().all(|b| b.is_ascii_hexdigit()) {
                return Err(bad(format!(
                    "shards[{i}] ({}): xxh3 {:?} is not 16 hex digits",
                    s.file, s.xxh3
                )));
            }
            offset = offset
                .checked_add(s.rows)
                .ok_or_else(|| bad(format!("shards[{i}]: row count overflows")))?;
        }
        if offset != self.total_rows {
            return Err(bad(format!(
                "total_rows is {} but the shards hold {offset}",
                self.total_rows
            )));
        }
        Ok(())
    }

    pub fn load(dir: &Path) -> Result<Self, ShardError> {
        let path = dir.join(MANIFEST_FILE);
        let text = std::fs::read(&path).map_err(|e| ShardError::io(&path, e))?;
        let m: Manifest = serde_json::from_slice(&text).map_err(|e| ShardError::Manifest {
            path: path.clone(),
            reason: e.to_string(),
        })?;
        m.validate(&path)?;
        Ok(m)
    }

    /// Serialize deterministically (sorted attrs, fixed field order, trailing
    /// newline) and publish atomically. Call this after every shard is durable.
    pub fn store(&self, dir: &Path) -> Result<(), ShardError> {
        let path = dir.join(MANIFEST_FILE);
        self.validate(&path)?;
        let mut bytes = serde_json::to_vec_pretty(self).expect("manifest serializes");
        bytes.push(b'\n');
        fsio::write_atomic(&path, &bytes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_escaping_names() {
        for n in [
            "../x.parquet",
            "/etc/passwd",
            "a/b.parquet",
            "..",
            "",
            ".hidden",
        ] {
            assert!(check_shard_name(n).is_err(), "{n} accepted");
        }
        assert!(check_shard_name("u000001-000.parquet").is_ok());
    }

    #[test]
    fn validate_catches_offset_and_total_errors() {
        let mut m = Manifest::new(RecordKind::ActionChunks, "x".into());
        m.push_shard("a.parquet".into(), 10, 100, "0123456789abcdef".into());
        m.push_shard("b.parquet".into(), 5, 100, "0123456789abcdef".into());
        assert!(m.validate(Path::new("m")).is_ok());
        assert_eq!(m.shards[1].row_offset, 10);
        let mut bad = m.clone();
        bad.shards[1].row_offset = 9;
        assert!(bad
            .validate(Path::new("m"))
            .unwrap_err()
            .to_string()
            .contains("row_offset"));
        let mut bad = m.clone();
        bad.total_rows = 16;
        assert!(bad
            .validate(Path::new("m"))
            .unwrap_err()
            .to_string()
            .contains("total_rows"));
        let mut bad = m;
        bad.shards[0].file = "../a.parquet".into();
        assert!(bad.validate(Path::new("m")).is_err());
    }
}
