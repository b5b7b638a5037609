//! `QA_TRAJ_UNDERSTANDING`: which sequence of image points is the path the
//! end effector takes next?
//!
//! The points are the recorded end-effector positions (the `*_ee_pos` state
//! slots, un-normalized through the dataset's statistics) at `POINTS`
//! moments spanning one chunk horizon from the frame shown, projected with
//! the episode's own camera calibration at that frame
//! ([`Calibration`]). Every option starts where the end effector is now, so
//! the start point gives nothing away: the distractors are the path that
//! led here, reversed, and the next moves of the same arm from other
//! moments of the episode, moved to start here (real motions, not noise).
//! An option whose points are on average closer than `MIN_GAP` pixels to
//! one already chosen is dropped, and a moment is only asked about when its
//! true path stays inside the image and travels at least `MIN_TRAVEL`
//! pixels (a still arm has no path to tell apart).

use std::collections::BTreeMap;
use std::path::PathBuf;

use records::perm::{epoch_key, FeistelPermutation};
use records::stats::{Field, Normalizer};
use records::StatsFile;
use serde_json::json;

use super::{Answer, Draft, Episode, Gen};
use crate::sources::agibot::camera::Calibration;
use crate::IngestError;

pub(super) const SUBTASK: &str = "QA_TRAJ_UNDERSTANDING";
/// Points per path (the first is the current position).
const POINTS: usize = 5;
const MIN_TRAVEL: f64 = 15.0;
const MIN_GAP: f64 = 10.0;

/// What trajectory questions need beyond the chunks.
pub(super) struct TrajData {
    /// Dataset name -> the root holding its `parameters/` folder.
    pub roots: BTreeMap<String, PathBuf>,
    pub stats: StatsFile,
    pub stats_path: PathBuf,
    /// Arm name and its x, y, z position slots.
    pub arms: Vec<(&'static str, [usize; 3])>,
    pub horizon: usize,
    /// The camera image's width and height in pixels (the calibration
    /// files do not record them).
    pub image_size: (u32, u32),
}

impl TrajData {
    /// The arms whose `<arm>_ee_pos.0-2` slots the dataset has.
    pub fn arms(slot_names: &[String]) -> Vec<(&'static str, [usize; 3])> {
        let find = |n: String| slot_names.iter().position(|s| *s == n);
        ["left", "right"]
            .into_iter()
            .filter_map(|arm| {
                let [x, y, z] = [0, 1, 2].map(|k| find(format!("{arm}_ee_pos.{k}")));
                Some((arm, [x?, y?, z?]))
            })
            .collect()
    }
}

type Path2 = Vec<[f64; 2]>;

/// One episode's camera and arm positions.
struct Scene {
    cal: Calibration,
    camera: String,
    /// Per arm, per chunk position: the position in the base frame.
    pos: Vec<Vec<Option<[f64; 3]>>>,
    /// Chunk position of each start frame.
    by_frame: BTreeMap<i64, usize>,
    /// Frames between consecutive points.
    step: i64,
    size: (f64, f64),
}

impl Scene {
    fn new(ep: &Episode, data: &TrajData) -> Result<Option<Scene>, IngestError> {
        let Some(root) = data.roots.get(ep.dataset) else {
            return Ok(None);
        };
        let first = &ep.chunks[0];
        let main = match ep.camera {
            Some(name) => first.cameras.iter().position(|c| c == name),
            None => (!first.cameras.is_empty()).then_some(0),
        };
        let Some(main) = main else {
            return Ok(None);
        };
        let Some(cal) = Calibration::find(root, &first.frames[main].0)? else {
            return Ok(None);
        };
        let norm = data
            .stats
            .normalizer(&first.embodiment, Field::State)
            .map_err(|r| IngestError::meta(&data.stats_path, r))?;
        let pos = data
            .arms
            .iter()
            .map(|(_, slots)| positions(ep, &norm, slots))
            .collect();
        Ok(Some(Scene {
            cal,
            camera: first.cameras[main].clone(),
            pos,
            by_frame: ep
                .chunks
                .iter()
                .enumerate()
                .map(|(i, c)| (c.start_frame, i))
                .collect(),
            step: (data.horizon / (POINTS - 1)).max(1) as i64,
            size: (data.image_size.0 as f64, data.image_size.1 as f64),
        }))
    }

    /// Positions of `arm` at `POINTS` frames from `f0`, `dir` steps apart.
    fn walk(&self, arm: usize, f0: i64, dir: i64) -> Option<Vec<[f64; 3]>> {
        (0..POINTS as i64)
            .map(|j| {
                let i = *self.by_frame.get(&(f0 + dir * j * self.step))?;
                self.pos[arm][i]
            })
            .collect()
    }

    /// `points` seen at frame `f0`, if every one is inside the image.
    fn project(&self, f0: i64, points: &[[f64; 3]]) -> Option<Path2> {
        let (w, h) = self.size;
        points
            .iter()
            .map(|&p| {
                let [u, v] = self.cal.project(f0 as usize, p)?;
                (u >= 0.0 && u < w && v >= 0.0 && v < h).then_some([u, v])
            })
            .collect()
    }

    /// The true path from frame `f0`, when it can be asked about.
    fn truth(&self, arm: usize, f0: i64) -> Option<Path2> {
        let path = self.project(f0, &self.walk(arm, f0, 1)?)?;
        let travel = path.iter().map(|p| dist(p, &path[0])).fold(0.0, f64::max);
        (travel >= MIN_TRAVEL).then_some(path)
    }

    /// Distractor paths for the question at `f0`, each starting where the
    /// arm is now: the path that led here (reversed), then the next moves
    /// of other moments `order` lists, shifted to start here.
    fn distractors(&self, arm: usize, f0: i64, truth: &Path2, order: &[i64]) -> Vec<Path2> {
        let here = self.walk(arm, f0, 1).expect("the true path exists")[0];
        let mut chosen = vec![truth.clone()];
        let back = self.walk(arm, f0, -1);
        let moved = order.iter().filter_map(|&m| {
            let w = self.walk(arm, m, 1)?;
            Some(
                w.iter()
                    .map(|p| add(here, sub(*p, w[0])))
                    .collect::<Vec<_>>(),
            )
        });
        for cand in back.into_iter().chain(moved) {
            if chosen.len() == 4 {
                break;
            }
            let Some(path) = self.project(f0, &cand) else {
                continue;
            };
            if chosen.iter().all(|c| mean_gap(c, &path) >= MIN_GAP) {
                chosen.push(path);
            }
        }
        chosen.split_off(1)
    }
}

/// The raw positions of one arm at each chunk's start.
fn positions(ep: &Episode, norm: &Normalizer, slots: &[usize; 3]) -> Vec<Option<[f64; 3]>> {
    ep.chunks
        .iter()
        .map(|c| {
            let v = slots.map(|s| c.state[s]);
            (v.iter().all(|x| x.is_finite()) && slots.iter().all(|&s| norm.has(s)))
                .then(|| std::array::from_fn(|k| norm.denormalize(slots[k], v[k]) as f64))
        })
        .collect()
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

fn dist(a: &[f64; 2], b: &[f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

fn mean_gap(a: &Path2, b: &Path2) -> f64 {
    a.iter().zip(b).map(|(p, q)| dist(p, q)).sum::<f64>() / a.len() as f64
}

/// `[(x, y), ...]` in whole pixels.
fn path_text(p: &Path2) -> String {
    let pts: Vec<String> = p
        .iter()
        .map(|[u, v]| format!("({}, {})", u.round(), v.round()))
        .collect();
    format!("[{}]", pts.join(", "))
}

impl Gen<'_> {
    pub(super) fn trajectory(
        &mut self,
        ep: &Episode,
        data: &TrajData,
        out: &mut Vec<Draft>,
    ) -> Result<(), IngestError> {
        if data.arms.is_empty() {
            return Ok(());
        }
        let Some(scene) = Scene::new(ep, data)? else {
            return Ok(());
        };
        let frames: Vec<i64> = ep.chunks.iter().map(|c| c.start_frame).collect();
        // Per arm the moments that can be asked about (an arm that does not
        // move in this episode has none).
        let askable: Vec<(usize, Vec<(i64, Path2)>)> = (0..data.arms.len())
            .map(|arm| {
                let at = frames
                    .iter()
                    .filter_map(|&f| Some((f, scene.truth(arm, f)?)));
                (arm, at.collect::<Vec<_>>())
            })
            .filter(|(_, at)| !at.is_empty())
            .collect();
        if askable.is_empty() {
            return Ok(());
        }
        let arms = askable.len() as u64;
        for k in 0..self.opts.per_episode {
            // Arms take turns; each arm's moments come in a seeded order.
            let (arm, asked) = &askable[self.pick("traj/arm", ep, k % arms, arms)];
            let arm = *arm;
            let n = asked.len() as u64;
            let (f0, truth) = &asked[self.pick(&format!("traj/{arm}"), ep, k / arms % n, n)];
            // Other moments at least a horizon away, in a seeded order.
            let far: Vec<i64> = frames
                .iter()
                .copied()
                .filter(|f| f.abs_diff(*f0) >= data.horizon as u64)
                .collect();
            let key = epoch_key(self.opts.seed, &format!("{}/traj/{k}", ep.key()), 0);
            let perm = FeistelPermutation::new(far.len() as u64, key);
            let order: Vec<i64> = (0..far.len() as u64)
                .map(|j| far[perm.apply(j) as usize])
                .collect();
            let others = scene.distractors(arm, *f0, truth, &order);
            if others.is_empty() {
                continue;
            }
            let (w, h) = data.image_size;
            let name = data.arms[arm].0;
            let span = scene.step * (POINTS as i64 - 1);
            out.push(Draft {
                subtask: SUBTASK,
                question: format!(
                    "The image is from the robot's {} camera ({w}x{h} pixels). The robot's task is: {} \
                     Which sequence of image points (x, y in pixels) is the path of the robot's \
                     {name} end effector over the next {span} frames?",
                    scene.camera,
                    ep.instruction()
                ),
                options: std::iter::once(truth)
                    .chain(&others)
                    .map(path_text)
                    .collect(),
                answer: Answer::Placed,
                at: vec![scene.by_frame[f0]],
                views: None,
                note: Some(json!({
                    "arm": name,
                    "frames": (0..POINTS as i64).map(|j| f0 + j * scene.step).collect::<Vec<_>>(),
                    "camera": scene.camera,
                })),
            });
        }
        Ok(())
    }
}
