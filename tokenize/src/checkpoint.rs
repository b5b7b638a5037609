//! Checkpoint directory format and crash-safe writes.
//!
//! A checkpoint is a directory with `model.safetensors` (weights),
//! `optimizer.safetensors` (AdamW moments and step count; training only) and
//! `config.json`. Each file is written as `*.tmp`, fsynced and renamed, and
//! `config.json` is written last and records the xxh3-64 of the other two:
//! a crash while overwriting an existing checkpoint can leave new weights next
//! to an old `config.json`, and the checksum turns that silent mix into a
//! clear "bad checkpoint" error instead of a resume from inconsistent state.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::rng::RngState;
use crate::{FactConfig, TokenizeError, TrainConfig};

pub(crate) const FORMAT: &str = "fact-checkpoint";
pub(crate) const VERSION: u32 = 1;
pub(crate) const MODEL_FILE: &str = "model.safetensors";
pub(crate) const OPT_FILE: &str = "optimizer.safetensors";
pub(crate) const CONFIG_FILE: &str = "config.json";

/// Contents of `config.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct CheckpointMeta {
    pub format: String,
    pub version: u32,
    pub model: FactConfig,
    pub train: Option<TrainConfig>,
    /// Optimiser steps completed.
    pub step: u64,
    /// The trainer's RNG state after `step` steps.
    pub rng: Option<RngState>,
    /// File name -> xxh3-64 (hex) of its bytes.
    pub files: BTreeMap<String, String>,
}

pub(crate) fn io_err(path: &Path, source: std::io::Error) -> TokenizeError {
    TokenizeError::Io {
        path: path.to_path_buf(),
        source,
    }
}

pub(crate) fn bad(path: &Path, reason: impl Into<String>) -> TokenizeError {
    TokenizeError::BadCheckpoint {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

pub(crate) fn hex64(v: u64) -> String {
    format!("{v:016x}")
}

/// Writes `bytes` to `path` via `path.tmp` + fsync + rename + directory
/// fsync: the one crash-safe publish every stage uses (with its crash points).
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), TokenizeError> {
    Ok(shards::fsio::write_atomic(path, bytes)?)
}

/// safetensors bytes of named tensors (sorted by name; deterministic).
pub(crate) fn serialize(tensors: &[(String, Tensor)]) -> Result<Vec<u8>, TokenizeError> {
    let sorted: BTreeMap<&str, &Tensor> = tensors.iter().map(|(n, t)| (n.as_str(), t)).collect();
    safetensors::serialize(sorted, None)
        .map_err(|e| TokenizeError::Candle(candle_core::Error::Msg(format!("safetensors: {e}"))))
}

pub(crate) fn read_meta(dir: &Path) -> Result<CheckpointMeta, TokenizeError> {
    let path = dir.join(CONFIG_FILE);
    let bytes = std::fs::read(&path).map_err(|e| io_err(&path, e))?;
    let v: serde_json::Value =
        serde_json::from_slice(&bytes).map_err(|e| bad(&path, format!("not JSON: {e}")))?;
    match v.get("format").and_then(|f| f.as_str()) {
        Some(FORMAT) => {}
        other => {
            return Err(bad(
                &path,
                format!("format is {other:?}, expected {FORMAT:?}"),
            ))
        }
    }
    match v.get("version").and_then(|f| f.as_u64()) {
        Some(x) if x == VERSION as u64 => {}
        other => {
            return Err(bad(
                &path,
                format!("unsupported version {other:?}, this build reads version {VERSION}"),
            ))
        }
    }
    let meta: CheckpointMeta =
        serde_json::from_value(v).map_err(|e| bad(&path, format!("invalid config: {e}")))?;
    meta.model
        .validate()
        .map_err(|e| bad(&path, format!("invalid model config: {e}")))?;
    if let Some(t) = &meta.train {
        t.validate()
            .map_err(|e| bad(&path, format!("invalid train config: {e}")))?;
    }
    Ok(meta)
}

/// Reads `dir/file`, verifies its checksum against `meta`, returns the bytes.
pub(crate) fn read_checked(
    dir: &Path,
    file: &str,
    meta: &CheckpointMeta,
) -> Result<Vec<u8>, TokenizeError> {
    let path = dir.join(file);
    let bytes = std::fs::read(&path).map_err(|e| io_err(&path, e))?;
    let want = meta.files.get(file).ok_or_else(|| {
        bad(
            &path,
            format!("{CONFIG_FILE} records no checksum for {file}"),
        )
    })?;
    let got = hex64(xxhash_rust::xxh3::xxh3_64(&bytes));
    if &got != want {
        return Err(bad(
            &path,
            format!("checksum {got} does not match {want} recorded in {CONFIG_FILE} (partial or mixed write?)"),
        ));
    }
    Ok(bytes)
}

pub(crate) fn load_tensors(
    path: &Path,
    bytes: &[u8],
    dev: &Device,
) -> Result<HashMap<String, Tensor>, TokenizeError> {
    candle_core::safetensors::load_buffer(bytes, dev)
        .map_err(|e| bad(path, format!("unreadable safetensors: {e}")))
}
