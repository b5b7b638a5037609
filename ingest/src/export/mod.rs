//! `pipeline export lerobot`: an `action_chunks` dataset back out as a
//! LeRobot v3.0 dataset, one row per frame in raw robot units.
//!
//! Why it exists: the chunks are normalized, padded windows in the unified
//! slot table, which only this system's readers understand. A LeRobot
//! dataset of exactly the episodes that survived ingest (filters and
//! failed units excluded) lets any LeRobot policy train on the same data,
//! and lets LeRobot's own tools check it. Chunks cannot be un-windowed
//! without loss (stride, padding, unmapped dimensions), so the frames are
//! read again from the sources through the `Source` trait, after checking
//! every input file against the manifest's provenance (size and xxh3): the
//! export is of the bytes the dataset was made from, or it fails naming
//! the file.
//!
//! Layout and types follow what LeRobot v3.0 writes (FORMAT.md, "LeRobot
//! export"). The export is built in `OUT.tmp-export` and renamed to `OUT`
//! when complete, so a failed export leaves nothing at `OUT`. Everything
//! runs in one thread in episode order, so the bytes do not depend on the
//! machine.

mod frames;
mod input;
mod meta;
mod stats;
mod videos;
mod write;

use std::path::{Path, PathBuf};

use crate::{IngestError, SourceConfig};
pub use frames::NameStyle;
use frames::{EpisodeRows, Frames};
use input::ChunkDataset;
use meta::{Feature, Info, Ordered, CHUNKS_SIZE, DATA_FILES_SIZE_IN_MB};
use stats::{stats_of, Stats};
use videos::{Camera, VideoSpan};
use write::EpisodeMeta;

/// Where, inside the export being built, stored camera images are encoded
/// before their files are placed (removed once they are).
const ENCODED: &str = ".encoded-videos";

/// What to export and how.
#[derive(Debug, Clone)]
pub struct ExportOptions {
    /// The `action_chunks` dataset.
    pub from: PathBuf,
    /// The LeRobot dataset to write (one source), or the folder of one
    /// dataset per source.
    pub out: PathBuf,
    /// An ingest config whose sources replace the dataset's job file's.
    pub config: Option<PathBuf>,
    pub names: NameStyle,
    /// ffmpeg, to read the video files' size and codec.
    pub ffmpeg: PathBuf,
    /// Copy camera videos (where every exported episode has its file).
    pub videos: bool,
    /// Replace `out` if it exists.
    pub force: bool,
}

/// One written LeRobot dataset.
#[derive(Debug, Clone)]
pub struct ExportedSource {
    pub source: String,
    pub dir: PathBuf,
    pub episodes: usize,
    pub frames: usize,
    pub tasks: usize,
    pub cameras: Vec<String>,
    /// Cameras left out, frame times put on the grid.
    pub warnings: Vec<String>,
}

/// Export `opts.from` to `opts.out`.
pub fn export_lerobot(opts: &ExportOptions) -> Result<Vec<ExportedSource>, IngestError> {
    let ds = ChunkDataset::open(&opts.from, opts.config.as_deref())?;
    if ds.episodes.is_empty() {
        return Err(IngestError::meta(
            &opts.from,
            "the dataset holds no episodes",
        ));
    }
    if opts.out.exists() && !opts.force {
        return Err(IngestError::meta(
            &opts.out,
            "already exists (pass --force to replace it)",
        ));
    }
    let tmp = tmp_dir(&opts.out);
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| IngestError::io(&tmp, e))?;
    }
    match export_all(&ds, &tmp, opts) {
        Ok(done) => publish(&tmp, &opts.out, done),
        Err(e) => {
            let _ = std::fs::remove_dir_all(&tmp);
            Err(e)
        }
    }
}

/// Where an export is built before it is renamed into place.
fn tmp_dir(out: &Path) -> PathBuf {
    let mut name = out.file_name().unwrap_or_default().to_os_string();
    name.push(".tmp-export");
    out.with_file_name(name)
}

fn export_all(
    ds: &ChunkDataset,
    tmp: &Path,
    opts: &ExportOptions,
) -> Result<Vec<ExportedSource>, IngestError> {
    let several = ds.sources.len() > 1;
    let mut done = Vec::new();
    for cfg in &ds.sources {
        if !ds.episodes.contains_key(&cfg.name) {
            tracing::warn!(
                "source {}: no episodes in the dataset; not exported",
                cfg.name
            );
            continue;
        }
        let dir = if several {
            tmp.join(&cfg.name)
        } else {
            tmp.to_path_buf()
        };
        done.push(export_source(ds, cfg, &dir, opts)?);
    }
    Ok(done)
}

fn publish(
    tmp: &Path,
    out: &Path,
    mut done: Vec<ExportedSource>,
) -> Result<Vec<ExportedSource>, IngestError> {
    if out.exists() {
        std::fs::remove_dir_all(out).map_err(|e| IngestError::io(out, e))?;
    }
    std::fs::rename(tmp, out).map_err(|e| IngestError::io(out, e))?;
    for d in &mut done {
        let rel = d
            .dir
            .strip_prefix(tmp)
            .unwrap_or(Path::new(""))
            .to_path_buf();
        d.dir = if rel.as_os_str().is_empty() {
            out.to_path_buf()
        } else {
            out.join(rel)
        };
    }
    Ok(done)
}

/// An exported episode's place: its index, first global row and data file.
struct Placed {
    index: i64,
    from: i64,
    data: (i64, i64),
}

/// LeRobot's file rule: episodes go to the current file until it would
/// reach the size limit, then to the next; `chunks_size` files per chunk.
struct FileCursor {
    limit: u64,
    chunk: i64,
    file: i64,
    bytes: u64,
}

impl FileCursor {
    fn new(limit_mb: u64) -> Self {
        FileCursor {
            limit: limit_mb << 20,
            chunk: 0,
            file: 0,
            bytes: 0,
        }
    }
    fn place(&mut self, bytes: u64) -> (i64, i64) {
        if self.bytes > 0 && self.bytes + bytes >= self.limit {
            self.file += 1;
            if self.file == CHUNKS_SIZE {
                self.chunk += 1;
                self.file = 0;
            }
            self.bytes = 0;
        }
        self.bytes += bytes;
        (self.chunk, self.file)
    }
}

/// Episodes renumbered 0.. in source order (LeRobot's episode_index is the
/// row of `meta/episodes`), rows numbered across the export, files by size
/// (estimated from the column widths, uncompressed).
fn place(f: &Frames, dims: (usize, usize)) -> Vec<Placed> {
    let row_bytes = 4 * (dims.0 + dims.1) as u64 + 4 + 4 * 8;
    let mut cursor = FileCursor::new(DATA_FILES_SIZE_IN_MB);
    let mut from = 0i64;
    f.episodes
        .iter()
        .enumerate()
        .map(|(i, ep)| {
            let p = Placed {
                index: i as i64,
                from,
                data: cursor.place(ep.len() as u64 * row_bytes),
            };
            from += ep.len() as i64;
            p
        })
        .collect()
}

fn dims(f: &Frames) -> (usize, usize) {
    (f.action_names.len(), f.state_names.len())
}

fn export_source(
    ds: &ChunkDataset,
    cfg: &SourceConfig,
    dir: &Path,
    opts: &ExportOptions,
) -> Result<ExportedSource, IngestError> {
    let recorded = ds.inputs_of(&cfg.name);
    input::verify_inputs(&cfg.path, &recorded)?;
    let frames = frames::read_frames(
        cfg,
        &ds.described(&cfg.name),
        &ds.slot_names(),
        &ds.episodes[&cfg.name],
        &recorded,
        opts.names,
    )?;
    let mut warnings = grid_warning(&frames).into_iter().collect::<Vec<_>>();
    let cameras = if opts.videos {
        let (c, w) = videos::plan_cameras(
            &cfg.path,
            &frames.episodes,
            frames.fps,
            &opts.ffmpeg,
            CHUNKS_SIZE,
            &dir.join(ENCODED),
        )?;
        warnings.extend(w);
        c
    } else {
        Vec::new()
    };
    for w in &warnings {
        tracing::warn!("source {}: {w}", cfg.name);
    }
    let placed = place(&frames, dims(&frames));
    write_data(dir, &frames, &placed)?;
    videos::copy_videos(&cameras, dir, CHUNKS_SIZE)?;
    let encoded = dir.join(ENCODED);
    if encoded.exists() {
        std::fs::remove_dir_all(&encoded).map_err(|e| IngestError::io(&encoded, e))?;
    }
    write_meta(dir, cfg, &frames, &placed, &cameras)?;
    Ok(ExportedSource {
        source: cfg.name.clone(),
        dir: dir.to_path_buf(),
        episodes: frames.episodes.len(),
        frames: frames.episodes.iter().map(EpisodeRows::len).sum(),
        tasks: frames.tasks.len(),
        cameras: cameras.iter().map(|c| c.key.clone()).collect(),
        warnings,
    })
}

fn grid_warning(f: &Frames) -> Option<String> {
    let (n, dev) = f.off_grid;
    (n > 0).then(|| {
        format!(
            "{n} of {} episodes have frame times up to {dev:.6} s off frame_index / fps \
             (more than LeRobot's {} s tolerance); their timestamps are written as frame_index / fps",
            f.episodes.len(),
            frames::GRID_TOLERANCE_S
        )
    })
}

fn data_file(dir: &Path, (chunk, file): (i64, i64)) -> PathBuf {
    dir.join(format!("data/chunk-{chunk:03}/file-{file:03}.parquet"))
}

fn write_data(dir: &Path, f: &Frames, placed: &[Placed]) -> Result<(), IngestError> {
    let dims = dims(f);
    let schema = write::data_schema(dims.0, dims.1);
    let mut i = 0;
    while i < placed.len() {
        let file = placed[i].data;
        let mut batches = Vec::new();
        while i < placed.len() && placed[i].data == file {
            let p = &placed[i];
            batches.push(write::episode_batch(
                &schema,
                &f.episodes[i],
                p.index,
                p.from,
                dims,
            )?);
            i += 1;
        }
        write::write_parquet(&data_file(dir, file), &schema, &batches)?;
    }
    Ok(())
}

/// Per feature (in `info.json` order, videos excluded): name, row-major
/// values as f64, width, integer.
fn feature_values(
    f: &Frames,
    ep: &EpisodeRows,
    p: &Placed,
) -> Vec<(&'static str, Vec<f64>, usize, bool)> {
    let n = ep.len() as i64;
    let floats = |v: &[f32]| v.iter().map(|x| *x as f64).collect::<Vec<f64>>();
    let ints = |r: std::ops::Range<i64>| r.map(|x| x as f64).collect::<Vec<f64>>();
    let (a, s) = dims(f);
    let mut out = vec![("action", floats(&ep.action), a, false)];
    if s > 0 {
        out.push(("observation.state", floats(&ep.state), s, false));
    }
    out.push(("timestamp", floats(&ep.timestamps), 1, false));
    out.push(("frame_index", ints(0..n), 1, true));
    out.push(("episode_index", vec![p.index as f64; n as usize], 1, true));
    out.push(("index", ints(p.from..p.from + n), 1, true));
    out.push((
        "task_index",
        ep.task.iter().map(|t| *t as f64).collect(),
        1,
        true,
    ));
    out
}

/// Per-episode statistics, and over the export, per feature.
fn all_stats(f: &Frames, placed: &[Placed]) -> (Vec<Vec<Stats>>, Vec<(&'static str, Stats)>) {
    let mut per_episode = Vec::with_capacity(placed.len());
    let mut all: Vec<(&'static str, Vec<f64>, usize, bool)> = Vec::new();
    for (ep, p) in f.episodes.iter().zip(placed) {
        let values = feature_values(f, ep, p);
        per_episode.push(
            values
                .iter()
                .map(|(_, v, d, int)| stats_of(v, *d, *int))
                .collect(),
        );
        if all.is_empty() {
            all = values;
        } else {
            for (acc, (_, v, _, _)) in all.iter_mut().zip(values) {
                acc.1.extend(v);
            }
        }
    }
    let global = all
        .into_iter()
        .map(|(name, v, d, int)| (name, stats_of(&v, d, int)))
        .collect();
    (per_episode, global)
}

fn features(f: &Frames, cameras: &[Camera]) -> Ordered<Feature> {
    let mut o = vec![("action".to_string(), Feature::vector(&f.action_names))];
    if !f.state_names.is_empty() {
        o.push(("observation.state".into(), Feature::vector(&f.state_names)));
    }
    for c in cameras {
        o.push((c.key.clone(), Feature::video(c, f.fps)));
    }
    o.push(("timestamp".into(), Feature::scalar("float32")));
    for name in ["frame_index", "episode_index", "index", "task_index"] {
        o.push((name.into(), Feature::scalar("int64")));
    }
    Ordered(o)
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), IngestError> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| IngestError::io(dir, e))?;
    }
    std::fs::write(path, bytes).map_err(|e| IngestError::io(path, e))
}

/// `meta/`: episodes, tasks, stats, and `info.json` last.
fn write_meta(
    dir: &Path,
    cfg: &SourceConfig,
    f: &Frames,
    placed: &[Placed],
    cameras: &[Camera],
) -> Result<(), IngestError> {
    let (per_episode, global) = all_stats(f, placed);
    let names: Vec<String> = global.iter().map(|(n, _)| n.to_string()).collect();
    write_episodes(dir, f, placed, cameras, per_episode, &names)?;
    let (schema, tasks) = write::tasks_batch(&f.tasks)?;
    write::write_parquet(&dir.join("meta/tasks.parquet"), &schema, &[tasks])?;
    let stats = Ordered(
        global
            .iter()
            .map(|(n, s)| (n.to_string(), meta::stats_json(s)))
            .collect(),
    );
    write_file(&dir.join("meta/stats.json"), &meta::to_json(&stats))?;
    let frames = f.episodes.iter().map(EpisodeRows::len).sum();
    let mut info = Info::new(
        &cfg.embodiment,
        (f.episodes.len(), frames, f.tasks.len()),
        f.fps,
    )
    .with_videos(!cameras.is_empty());
    info.features = features(f, cameras);
    write_file(&dir.join("meta/info.json"), &meta::to_json(&info))
}

fn write_episodes(
    dir: &Path,
    f: &Frames,
    placed: &[Placed],
    cameras: &[Camera],
    per_episode: Vec<Vec<Stats>>,
    features: &[String],
) -> Result<(), IngestError> {
    let width: usize = 1 + dims(f).0 + dims(f).1 + 5;
    let row_bytes = (200 + 8 * 10 * width + 64 * cameras.len()) as u64;
    let mut cursor = FileCursor::new(DATA_FILES_SIZE_IN_MB);
    let rows: Vec<EpisodeMeta> = f
        .episodes
        .iter()
        .zip(placed)
        .zip(per_episode)
        .map(|((ep, p), stats)| EpisodeMeta {
            index: p.index,
            tasks: &ep.tasks,
            length: ep.len() as i64,
            data: p.data,
            rows: (p.from, p.from + ep.len() as i64),
            videos: cameras
                .iter()
                .map(|c| &c.spans[p.index as usize])
                .collect::<Vec<&VideoSpan>>(),
            stats,
            meta: cursor.place(row_bytes),
        })
        .collect();
    let keys: Vec<String> = cameras.iter().map(|c| c.key.clone()).collect();
    let mut i = 0;
    while i < rows.len() {
        let at = rows[i].meta;
        let end = i + rows[i..].iter().take_while(|r| r.meta == at).count();
        let batch = write::episodes_batch(&rows[i..end], &keys, features)?;
        let path = dir.join(format!(
            "meta/episodes/chunk-{:03}/file-{:03}.parquet",
            at.0, at.1
        ));
        write::write_parquet(&path, &batch.schema(), &[batch])?;
        i = end;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn files_roll_over_at_the_limit_and_chunks_at_chunks_size() {
        let mut c = FileCursor::new(1);
        assert_eq!(c.place(600 << 10), (0, 0));
        assert_eq!(c.place(600 << 10), (0, 1));
        c.file = CHUNKS_SIZE - 1;
        assert_eq!(c.place(2 << 20), (1, 0));
    }

    #[test]
    fn tmp_is_a_sibling() {
        assert_eq!(tmp_dir(Path::new("/a/b")), PathBuf::from("/a/b.tmp-export"));
    }
}
