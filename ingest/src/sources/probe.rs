//! A one-source config read off the dataset itself, for
//! `pipeline validate PATH --type T`: someone who was handed a dataset
//! wants to know what is wrong with it before writing an ingest config.
//!
//! The checks read raw values and never normalize, so no slot mapping is
//! needed; the config maps every dimension to `skip` with as many entries
//! as the data has (read from the metadata: LeRobot's `meta/info.json`,
//! RLDS's `features.json`, the first HDF5 episode's datasets), and the
//! source opens exactly as it would under a real config. AgiBot World
//! derives its mapping from its default key tables. A bag needs a topic
//! map, which only a config can give.

use std::path::Path;

use serde_json::{json, Value};

use crate::formats::hdf5::H5;
use crate::{IngestConfig, IngestError, SourceKind};

/// The config that checks the dataset at `path` as a `kind` source, with
/// `fps` where the format does not record it.
pub fn single_source(
    path: &Path,
    kind: SourceKind,
    fps: Option<f64>,
) -> Result<IngestConfig, IngestError> {
    let base = |p: &Path| {
        p.file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default()
    };
    // A TFDS version folder (`1.0.0`) is named with its dataset's folder.
    let mut name = base(path);
    if name.starts_with(|c: char| c.is_ascii_digit()) {
        if let Some(parent) = path.parent().map(base).filter(|p| !p.is_empty()) {
            name = format!("{parent}-{name}");
        }
    }
    let name: String = name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "_.-".contains(c) {
                c
            } else {
                '_'
            }
        })
        .collect();
    let mut src = json!({
        "name": if name.is_empty() { "dataset".into() } else { name },
        "type": kind,
        "path": path,
        "embodiment": "unknown",
    });
    if let Some(f) = fps {
        src["fps"] = json!(f);
    }
    let (action, state) = match kind {
        SourceKind::Lerobot => lerobot_widths(path)?,
        SourceKind::Rlds => {
            let cfg = parse(src.clone(), Some((1, 0)))?;
            crate::sources::rlds::step_widths(&cfg.sources[0])?
        }
        SourceKind::Aloha => {
            // The files carry no task text; the checks do not need one.
            src["instruction"] = json!("(no task text)");
            aloha_widths(path)?
        }
        SourceKind::Agibot => (0, 0),
        SourceKind::Bag => {
            return Err(IngestError::config(
                "--type bag",
                "a recording's topics must be mapped (sources.bag): validate it with --config",
            ))
        }
    };
    let widths = (kind != SourceKind::Agibot).then_some((action, state));
    parse(src, widths)
}

/// The config of one source `src` with `skip` slots for `(action, state)`
/// dimensions (none: the source derives them).
fn parse(mut src: Value, widths: Option<(usize, usize)>) -> Result<IngestConfig, IngestError> {
    if let Some((a, s)) = widths {
        src["slots"] = json!({"action": vec!["skip"; a]});
        if s == 0 {
            src["columns"] = json!({"state": ""});
        } else if s != a {
            src["slots"]["state"] = json!(vec!["skip"; s]);
        }
    }
    let mut cfg: IngestConfig = serde_json::from_value(json!({ "sources": [src] }))
        .map_err(|e| IngestError::config("--type", e.to_string()))?;
    cfg.resolve_derived()?;
    cfg.validate()?;
    Ok(cfg)
}

/// Widths of `action` and `observation.state` in `meta/info.json`.
fn lerobot_widths(root: &Path) -> Result<(usize, usize), IngestError> {
    let info_path = root.join("meta/info.json");
    let info = super::read_json(&info_path)?;
    let width = |key: &str| -> usize {
        info["features"][key]["shape"]
            .as_array()
            .map(|s| s.iter().filter_map(Value::as_u64).product::<u64>() as usize)
            .unwrap_or(0)
    };
    match width("action") {
        0 => Err(IngestError::meta(
            &info_path,
            "features has no \"action\" with a shape",
        )),
        a => Ok((a, width("observation.state"))),
    }
}

/// Widths of `/action` and `/observations/qpos` in the first
/// `episode_N.hdf5` of `root`.
fn aloha_widths(root: &Path) -> Result<(usize, usize), IngestError> {
    let first = std::fs::read_dir(root)
        .map_err(|e| IngestError::io(root, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("episode_") && n.ends_with(".hdf5"))
        })
        .min()
        .ok_or_else(|| IngestError::meta(root, "no episode_N.hdf5 file"))?;
    let h5 = H5::open(&first).map_err(|r| IngestError::meta(&first, r))?;
    let width = |key: &str| -> Result<usize, IngestError> {
        let shape = h5.shape(key).map_err(|r| IngestError::meta(&first, r))?;
        Ok(shape.map_or(0, |(s, _)| s.get(1).copied().unwrap_or(1)))
    };
    match width("/action")? {
        0 => Err(IngestError::meta(&first, "no /action dataset")),
        a => Ok((a, width("/observations/qpos")?)),
    }
}
