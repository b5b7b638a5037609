//! Camera calibration of AgiBot World episodes: where a point of the robot's
//! base frame appears in a camera image.
//!
//! Trajectory questions draw the end effector's future path in the head
//! camera, so the projection must be the one the release's own calibration
//! implies, quirks included:
//!
//! * the files sit in `parameters/<task>/<episode>/camera/` or, as AgiBot
//!   World Beta ships them, in `parameters/<task>/<episode>/parameters/camera/`;
//! * `<cam>_intrinsic_params.json` is `{"intrinsic": {fx, fy, ppx, ppy}}`
//!   (`cx` / `cy` accepted for the principal point) with optional OpenCV
//!   distortion `k1, k2, p1, p2, k3` (absent = 0);
//! * `<cam>_extrinsic_params_aligned.json` (else `<cam>_extrinsic_params.json`)
//!   is one `{"extrinsic": {rotation_matrix, translation_vector}}` or a list
//!   of them, one per frame (the head moves); the entries may also be the
//!   bare `{rotation_matrix, translation_vector}`. Each is the camera's pose
//!   in the base frame: `p_base = R p_cam + t`, so a base point projects
//!   through `R^T (p - t)`, then the pinhole and the distortion model of
//!   OpenCV's `projectPoints`.
//!
//! A camera is named by its video's file stem with `_color` dropped
//! (`head_color.mp4` -> `head`).

use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::sources::read_json;
use crate::IngestError;

/// The folders (relative to the dataset root) that may hold an episode's
/// camera parameters, in the order they are tried.
pub fn parameter_dirs(task_episode: &str) -> [String; 2] {
    [
        format!("parameters/{task_episode}/parameters/camera"),
        format!("parameters/{task_episode}/camera"),
    ]
}

/// One camera pose: `p_base = r * p_cam + t` (`r` row-major).
#[derive(Debug, Clone, PartialEq)]
struct Pose {
    r: [[f64; 3]; 3],
    t: [f64; 3],
}

/// A calibrated camera of one episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// k1, k2, p1, p2, k3.
    pub dist: [f64; 5],
    /// One pose for the whole episode, or one per frame.
    poses: Vec<Pose>,
}

impl Calibration {
    /// The calibration of the camera whose video is `video` (relative to
    /// `root`, `observations/<task>/<episode>/videos/<cam>.mp4`); `None`
    /// when the video is not in that layout or the episode has no
    /// parameter files for the camera.
    pub fn find(root: &Path, video: &str) -> Result<Option<Calibration>, IngestError> {
        let parts: Vec<&str> = video.split('/').collect();
        let [obs, task, episode, videos, file] = parts[..] else {
            return Ok(None);
        };
        if obs != "observations" || videos != "videos" {
            return Ok(None);
        }
        let stem = file.strip_suffix(".mp4").unwrap_or(file);
        let cam = stem.strip_suffix("_color").unwrap_or(stem);
        for dir in parameter_dirs(&format!("{task}/{episode}")) {
            let dir = root.join(dir);
            let intrinsic = dir.join(format!("{cam}_intrinsic_params.json"));
            if !intrinsic.is_file() {
                continue;
            }
            let extrinsic = ["_extrinsic_params_aligned.json", "_extrinsic_params.json"]
                .iter()
                .map(|s| dir.join(format!("{cam}{s}")))
                .find(|p| p.is_file());
            let Some(extrinsic) = extrinsic else {
                return Ok(None);
            };
            return Calibration::load(&intrinsic, &extrinsic).map(Some);
        }
        Ok(None)
    }

    /// Reads one camera's intrinsic and extrinsic files.
    pub fn load(intrinsic: &Path, extrinsic: &Path) -> Result<Calibration, IngestError> {
        let k = read_json(intrinsic)?;
        let k = k
            .get("intrinsic")
            .ok_or_else(|| IngestError::meta(intrinsic, "no \"intrinsic\" object"))?;
        let num = |names: &[&str], default: Option<f64>| -> Result<f64, IngestError> {
            match names.iter().find_map(|n| k.get(*n)) {
                Some(v) => v.as_f64().filter(|x| x.is_finite()).ok_or_else(|| {
                    IngestError::meta(intrinsic, format!("intrinsic.{}: not a number", names[0]))
                }),
                None => default.ok_or_else(|| {
                    IngestError::meta(intrinsic, format!("intrinsic.{}: missing", names[0]))
                }),
            }
        };
        let (fx, fy) = (num(&["fx"], None)?, num(&["fy"], None)?);
        if fx <= 0.0 || fy <= 0.0 {
            return Err(IngestError::meta(
                intrinsic,
                "intrinsic.fx / fy must be > 0",
            ));
        }
        let mut dist = [0.0; 5];
        for (d, n) in dist.iter_mut().zip(["k1", "k2", "p1", "p2", "k3"]) {
            *d = num(&[n], Some(0.0))?;
        }
        let poses = read_poses(extrinsic)?;
        Ok(Calibration {
            fx,
            fy,
            cx: num(&["ppx", "cx"], None)?,
            cy: num(&["ppy", "cy"], None)?,
            dist,
            poses,
        })
    }

    /// Whether the camera has a pose for `frame` (a single pose covers all).
    pub fn covers(&self, frame: usize) -> bool {
        self.poses.len() == 1 || frame < self.poses.len()
    }

    /// Pixel coordinates of base-frame point `p` seen at `frame`; `None`
    /// when it is behind the camera or the frame has no pose.
    pub fn project(&self, frame: usize, p: [f64; 3]) -> Option<[f64; 2]> {
        if !self.covers(frame) {
            return None;
        }
        let pose = &self.poses[if self.poses.len() == 1 { 0 } else { frame }];
        let d = [p[0] - pose.t[0], p[1] - pose.t[1], p[2] - pose.t[2]];
        // R^T d: column j of R dotted with d.
        let c: [f64; 3] = std::array::from_fn(|j| (0..3).map(|i| pose.r[i][j] * d[i]).sum());
        if c[2] <= 1e-6 {
            return None;
        }
        let (x, y) = (c[0] / c[2], c[1] / c[2]);
        let [k1, k2, p1, p2, k3] = self.dist;
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
        Some([self.fx * xd + self.cx, self.fy * yd + self.cy])
    }
}

fn read_poses(path: &Path) -> Result<Vec<Pose>, IngestError> {
    let v = read_json(path)?;
    let entries: Vec<&Value> = match &v {
        Value::Array(a) => a.iter().collect(),
        one => vec![one],
    };
    if entries.is_empty() {
        return Err(IngestError::meta(path, "no extrinsic entries"));
    }
    entries
        .iter()
        .enumerate()
        .map(|(i, e)| pose(e.get("extrinsic").unwrap_or(e)).map_err(|r| bad_pose(path, i, r)))
        .collect()
}

fn bad_pose(path: &Path, i: usize, reason: String) -> IngestError {
    IngestError::meta(
        PathBuf::from(path),
        format!("extrinsic entry {i}: {reason}"),
    )
}

fn pose(e: &Value) -> Result<Pose, String> {
    let nums = |v: Option<&Value>, n: usize, what: &str| -> Result<Vec<f64>, String> {
        let a = v
            .and_then(Value::as_array)
            .filter(|a| a.len() == n)
            .ok_or_else(|| format!("{what}: expected {n} values"))?;
        a.iter()
            .map(|x| {
                x.as_f64()
                    .filter(|x| x.is_finite())
                    .ok_or_else(|| format!("{what}: not a number"))
            })
            .collect()
    };
    let rows = e
        .get("rotation_matrix")
        .and_then(Value::as_array)
        .filter(|r| r.len() == 3)
        .ok_or("rotation_matrix: expected 3 rows of 3")?;
    let mut r = [[0.0; 3]; 3];
    for (i, row) in rows.iter().enumerate() {
        let v = nums(Some(row), 3, "rotation_matrix")?;
        r[i] = [v[0], v[1], v[2]];
    }
    let t = nums(e.get("translation_vector"), 3, "translation_vector")?;
    Ok(Pose {
        r,
        t: [t[0], t[1], t[2]],
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_point_on_the_optical_axis_lands_on_the_principal_point() {
        // Camera at (1, 0, 0) looking along base -x: camera z = base -x,
        // camera x = base y, camera y = base -z (columns of R).
        let cal = Calibration {
            fx: 500.0,
            fy: 400.0,
            cx: 320.0,
            cy: 240.0,
            dist: [0.0; 5],
            poses: vec![Pose {
                r: [[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]],
                t: [1.0, 0.0, 0.0],
            }],
        };
        assert_eq!(cal.project(0, [0.0, 0.0, 0.0]), Some([320.0, 240.0]));
        // 0.1 m to the base's +y at 1 m depth: 0.1 * fx to the right;
        // 0.2 m up (+z): 0.2 * fy up the image.
        let p = cal.project(7, [0.0, 0.1, 0.2]).unwrap();
        assert!(
            (p[0] - 370.0).abs() < 1e-9 && (p[1] - 160.0).abs() < 1e-9,
            "{p:?}"
        );
        assert_eq!(cal.project(0, [2.0, 0.0, 0.0]), None, "behind the camera");
    }
}
