//! Camera videos of an export: which cameras have a video file for every
//! exported episode, what ffmpeg says the files are, and their copies in
//! the v3.0 layout (one output file per source file; an episode's
//! `from_timestamp` is its offset in that file).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::frames::EpisodeRows;
use crate::IngestError;

/// LeRobot v3.0's video file template.
pub(crate) const VIDEO_PATH: &str =
    "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";

/// What ffmpeg reports about a camera's first file.
pub(crate) type Probe = crate::formats::video::VideoHeader;

/// Where one episode's frames of a camera are.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct VideoSpan {
    pub chunk: i64,
    pub file: i64,
    pub from: f64,
    pub to: f64,
}

/// A camera in the export.
pub(crate) struct Camera {
    /// The feature key (`observation.images.<camera>`).
    pub key: String,
    pub probe: Probe,
    /// Distinct source files (absolute), in output file order.
    pub files: Vec<PathBuf>,
    /// Per exported episode, in order.
    pub spans: Vec<VideoSpan>,
}

/// The feature key of a source camera.
pub(crate) fn camera_key(camera: &str) -> String {
    if camera.starts_with("observation.") {
        camera.to_string()
    } else {
        format!("observation.images.{camera}")
    }
}

/// The cameras to export, and a warning for each one left out. Cameras
/// stored as images (HDF5 image rows, a recording's image topic) are
/// encoded to one mp4 per episode under `scratch`, then copied like files.
pub(crate) fn plan_cameras(
    root: &Path,
    episodes: &[EpisodeRows],
    fps: f64,
    ffmpeg: &Path,
    chunks_size: i64,
    scratch: &Path,
) -> Result<(Vec<Camera>, Vec<String>), IngestError> {
    let mut names: Vec<String> = Vec::new();
    for ep in episodes {
        for v in &ep.videos {
            if !names.contains(&v.camera) {
                names.push(v.camera.clone());
            }
        }
    }
    let (mut cameras, mut warnings) = (Vec::new(), Vec::new());
    if !names.is_empty() {
        ffmpeg_runs(ffmpeg)?;
    }
    for name in names {
        match camera_files(root, episodes, &name)
            .or_else(|stored| match stored {
                Stored::Images => encode_camera(root, episodes, &name, fps, ffmpeg, scratch),
                Stored::Missing(why) => Err(why),
            })
            .and_then(|paths| camera(&name, paths, episodes, fps, ffmpeg, chunks_size))
        {
            Ok(c) => cameras.push(c),
            Err(w) => warnings.push(w),
        }
    }
    Ok((cameras, warnings))
}

/// An ffmpeg that does not start is the user's to fix (a file ffmpeg
/// cannot read only leaves its camera out).
fn ffmpeg_runs(ffmpeg: &Path) -> Result<(), IngestError> {
    match std::process::Command::new(ffmpeg).arg("-version").output() {
        Ok(o) if o.status.success() => Ok(()),
        r => Err(IngestError::config(
            "--ffmpeg",
            format!(
                "cannot run {} ({}) to read the videos' size and codec: install ffmpeg, pass \
                 --ffmpeg PATH / set PIPELINE_FFMPEG, or export with --no-videos",
                ffmpeg.display(),
                r.map_or_else(|e| e.to_string(), |o| format!("exit {:?}", o.status.code()))
            ),
        )),
    }
}

/// Why a camera has no video file per episode.
enum Stored {
    /// Its frames are stored images (`<file>#<dataset or topic>`).
    Images,
    /// Files are missing: the warning.
    Missing(String),
}

/// Per episode, the camera's stored images encoded to an mp4 under
/// `scratch` (offset 0), one frame per exported frame: the image the
/// source shows at that frame's time.
fn encode_camera(
    root: &Path,
    episodes: &[EpisodeRows],
    name: &str,
    fps: f64,
    ffmpeg: &Path,
    scratch: &Path,
) -> Result<Vec<(PathBuf, f64)>, String> {
    let dir = scratch.join(camera_key(name));
    std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let mut out = Vec::with_capacity(episodes.len());
    let mut size = None;
    for (k, ep) in episodes.iter().enumerate() {
        let v =
            ep.videos.iter().find(|v| v.camera == name).ok_or_else(|| {
                format!("camera {name}: episode {} has no stream", ep.source_index)
            })?;
        let frames: Vec<i64> = ep
            .timestamps
            .iter()
            .map(|&t| v.frame_at(t as f64).frame_index)
            .collect();
        let why = |e: String| {
            format!(
                "camera {name}: episode {}: {e}; the camera is left out of the export",
                ep.source_index
            )
        };
        let stills = crate::stages::frames::read_stills(root, &v.path, &frames).map_err(why)?;
        // Every episode at the size of the first one's first image.
        if size.is_none() {
            let (w, h) = stills
                .first()
                .and_then(|s| s.size())
                .ok_or_else(|| why("the first image's size is unreadable".into()))?;
            size = Some((w + w % 2, h + h % 2));
        }
        let file = dir.join(format!("episode-{k:06}.mp4"));
        let size = size.expect("set above");
        crate::stages::frames::encode_video(ffmpeg, &stills, fps, size, &file).map_err(why)?;
        out.push((file, 0.0));
    }
    Ok(out)
}

/// Per episode, the camera's file and its offset; or why it has none.
fn camera_files(
    root: &Path,
    episodes: &[EpisodeRows],
    name: &str,
) -> Result<Vec<(PathBuf, f64)>, Stored> {
    let mut out = Vec::with_capacity(episodes.len());
    let mut missing: Vec<String> = Vec::new();
    for ep in episodes {
        match ep.videos.iter().find(|v| v.camera == name) {
            Some(v) if v.path.contains('#') => return Err(Stored::Images),
            Some(v) if root.join(&v.path).is_file() => {
                out.push((root.join(&v.path), v.time_offset));
            }
            Some(v) => missing.push(v.path.clone()),
            None => missing.push(format!(
                "(episode {} has no {name} stream)",
                ep.source_index
            )),
        }
    }
    if missing.is_empty() {
        return Ok(out);
    }
    Err(Stored::Missing(format!(
        "camera {name}: video files missing for {} of {} exported episodes (first: {}); \
         the camera is left out of the export",
        missing.len(),
        episodes.len(),
        missing[0]
    )))
}

fn camera(
    name: &str,
    paths: Vec<(PathBuf, f64)>,
    episodes: &[EpisodeRows],
    fps: f64,
    ffmpeg: &Path,
    chunks_size: i64,
) -> Result<Camera, String> {
    let mut index: BTreeMap<PathBuf, i64> = BTreeMap::new();
    let mut files = Vec::new();
    let mut spans = Vec::with_capacity(paths.len());
    for ((path, offset), ep) in paths.into_iter().zip(episodes) {
        let i = *index.entry(path.clone()).or_insert_with(|| {
            files.push(path.clone());
            files.len() as i64 - 1
        });
        spans.push(VideoSpan {
            chunk: i / chunks_size,
            file: i % chunks_size,
            from: offset,
            to: offset + ep.len() as f64 / fps,
        });
    }
    let probe = crate::formats::video::header(ffmpeg, &files[0]).map_err(|e| {
        format!(
            "camera {name}: ffmpeg ({}) cannot read {}: {e}; the camera is left out of the export",
            ffmpeg.display(),
            files[0].display()
        )
    })?;
    Ok(Camera {
        key: camera_key(name),
        probe,
        files,
        spans,
    })
}

/// Copy every camera's files to `out` in the v3.0 layout.
pub(crate) fn copy_videos(
    cameras: &[Camera],
    out: &Path,
    chunks_size: i64,
) -> Result<(), IngestError> {
    for c in cameras {
        for (i, src) in c.files.iter().enumerate() {
            let (chunk, file) = (i as i64 / chunks_size, i as i64 % chunks_size);
            let dst = out.join(format!(
                "videos/{}/chunk-{chunk:03}/file-{file:03}.mp4",
                c.key
            ));
            let dir = dst.parent().expect("has a parent");
            std::fs::create_dir_all(dir).map_err(|e| IngestError::io(dir, e))?;
            std::fs::copy(src, &dst).map_err(|e| IngestError::io(src, e))?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_lerobot_image_features() {
        assert_eq!(camera_key("head_color"), "observation.images.head_color");
        assert_eq!(
            camera_key("observation.images.top"),
            "observation.images.top"
        );
    }
}
