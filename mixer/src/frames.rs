//! The stored size of every frame an `images` dataset holds, for counting
//! vision tokens. The trainer is handed the frames `pipeline frames` wrote
//! (often smaller than the camera's: `--max-side 448` stores a 640x480
//! frame at 448x336, 192 Qwen2-VL tokens instead of 391), so a count from
//! the camera's size would plan sequences the trainer never sees. A source
//! that names its `images` dataset is counted from the sizes stored there,
//! frame by frame; one that also declares `frame_size` must agree with
//! them, or the mix is refused with both sizes named.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use arrow_array::{Array, Int32Array, StringArray};
use records::{ImagesAttrs, KindAttrs};

use crate::MixError;

/// `height x width` of each stored frame, by its key (`<video>#frame=<N>`,
/// the key the trainer's `ImageStore` looks up).
#[derive(Debug, Default)]
pub struct FrameSizes {
    sizes: HashMap<String, (u64, u64)>,
    /// The dataset they were read from.
    path: PathBuf,
}

impl FrameSizes {
    /// Reads the `key`, `height` and `width` of every row of the `images`
    /// dataset at `path` (checked open: sizes, checksums, kind, schema).
    pub fn open(source_id: &str, path: &Path) -> Result<Self, MixError> {
        let err = |reason: String| MixError::Source {
            source_id: source_id.to_string(),
            path: path.to_path_buf(),
            reason: format!("images dataset: {reason}"),
        };
        let d = ImagesAttrs::open(path).map_err(|e| err(e.to_string()))?;
        let mut sizes = HashMap::with_capacity(d.shards.len() as usize);
        for rb in d.shards.iter() {
            let rb = rb.map_err(|e| err(e.to_string()))?;
            let col = |name: &str| {
                rb.column_by_name(name)
                    .ok_or_else(|| err(format!("no column {name}")))
            };
            let keys = col("key")?.as_any().downcast_ref::<StringArray>().cloned();
            let hs = col("height")?
                .as_any()
                .downcast_ref::<Int32Array>()
                .cloned();
            let ws = col("width")?.as_any().downcast_ref::<Int32Array>().cloned();
            let (Some(keys), Some(hs), Some(ws)) = (keys, hs, ws) else {
                return Err(err("key, height or width has the wrong type".into()));
            };
            for i in 0..keys.len() {
                let (h, w) = (hs.value(i), ws.value(i));
                if h <= 0 || w <= 0 {
                    return Err(err(format!("frame {} is {w}x{h} pixels", keys.value(i))));
                }
                sizes.insert(keys.value(i).to_string(), (h as u64, w as u64));
            }
        }
        Ok(FrameSizes {
            sizes,
            path: path.to_path_buf(),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// `(height, width)` of the frame stored under `key`.
    pub fn get(&self, key: &str) -> Result<(u64, u64), String> {
        self.sizes.get(key).copied().ok_or_else(|| {
            format!(
                "frame {key} is not in the images dataset {} (the trainer would get no image for it): extract the frames of this source with `pipeline frames`",
                self.path.display()
            )
        })
    }

    /// Refuses a declared `[height, width]` that is not the size of every
    /// stored frame.
    pub fn check_declared(&self, declared: [u64; 2]) -> Result<(), String> {
        let mut other: Vec<(u64, u64)> = self
            .sizes
            .values()
            .filter(|&&hw| hw != (declared[0], declared[1]))
            .copied()
            .collect();
        other.sort_unstable();
        other.dedup();
        match other.first() {
            None => Ok(()),
            Some(&(h, w)) => Err(format!(
                "[{}, {}] declares {}x{} frames, but the frames in {} are stored at {w}x{h}{} and the trainer gets those: remove frame_size to count from the stored frames, or extract them at the declared size (`pipeline frames --max-side 0`)",
                declared[0],
                declared[1],
                declared[1],
                declared[0],
                self.path.display(),
                if other.len() > 1 { format!(" (and {} other sizes)", other.len() - 1) } else { String::new() },
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sizes(entries: &[(&str, (u64, u64))]) -> FrameSizes {
        FrameSizes {
            sizes: entries.iter().map(|(k, hw)| (k.to_string(), *hw)).collect(),
            path: PathBuf::from("frames"),
        }
    }

    #[test]
    fn declared_sizes_must_be_the_stored_ones() {
        let f = sizes(&[("v.mp4#frame=0", (336, 448)), ("v.mp4#frame=9", (336, 448))]);
        let e = f.check_declared([480, 640]).unwrap_err();
        assert!(e.contains("640x480") && e.contains("448x336"), "{e}");
        assert!(f.check_declared([336, 448]).is_ok());
        assert_eq!(f.get("v.mp4#frame=9").unwrap(), (336, 448));
        let e = f.get("v.mp4#frame=3").unwrap_err();
        assert!(
            e.contains("v.mp4#frame=3") && e.contains("pipeline frames"),
            "{e}"
        );
        let mixed = sizes(&[
            ("a#frame=0", (336, 448)),
            ("b#frame=0", (120, 160)),
            ("c#frame=0", (480, 640)),
        ]);
        let e = mixed.check_declared([480, 640]).unwrap_err();
        assert!(e.contains("and 1 other sizes"), "{e}");
    }
}
