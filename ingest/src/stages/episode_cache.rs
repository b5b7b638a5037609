//! The episodes of a unit, kept between the ingest passes for sources whose
//! episodes are a small fraction of the bytes they are read from.
//!
//! Ingest reads every unit three times (statistics, exact quantiles,
//! chunks), because normalization needs global statistics first. For a
//! robot recording that means reading gigabytes of camera messages three
//! times to get a few megabytes of joint states. Such sources
//! ([`Source::keep_between_passes`]) have the first pass that reads a unit
//! write its validated episodes and the input files it hashed to
//! `_jobs/stats/episodes/u<unit>.bin`; the later passes replay that file, so the
//! three passes see the same values by construction and the recording is
//! read once. The file is an optimization only: a missing, short or
//! corrupt one (checked by its xxh3) is read from the source again, giving
//! the same episodes. It lives in the statistics pass's folder: whatever
//! restarts that pass (a changed config, removing the folder to recompute
//! from the inputs as they are now) drops it with the statistics.
//!
//! Layout: `VLAEPIS1`, u64 payload length, payload, u64 xxh3-64 of the
//! payload; numbers little-endian, floats by their bits (exact), strings
//! and lists length-prefixed (u64).

use std::path::{Path, PathBuf};

use shards::InputFile;

use crate::sources::{Episode, EpisodeRef, RecordedFrame, Segment, Source, VideoStream};
use crate::IngestError;

const MAGIC: &[u8; 8] = b"VLAEPIS1";
/// The folder, under the statistics pass's job folder.
pub(crate) const DIR: &str = "stats/episodes";

fn file_of(out: &Path, unit: u32) -> PathBuf {
    out.join(records::JOBS_DIR)
        .join(DIR)
        .join(format!("u{unit:06}.bin"))
}

/// Reads `eps` of `src` for unit `unit` of the dataset at `out`, through the
/// kept episodes where the source keeps them; `sink` and `inputs` see what
/// a direct read would give.
pub(crate) fn read(
    out: &Path,
    unit: u32,
    src: &dyn Source,
    eps: &[EpisodeRef],
    inputs: &mut Vec<InputFile>,
    sink: &mut dyn FnMut(Episode) -> Result<(), IngestError>,
) -> Result<(), IngestError> {
    if !src.keep_between_passes() {
        return src.read(eps, inputs, sink);
    }
    let path = file_of(out, unit);
    if let Some((kept_inputs, episodes)) = load(&path) {
        inputs.extend(kept_inputs);
        return episodes.into_iter().try_for_each(sink);
    }
    // Each episode is encoded as it passes, not copied and kept.
    let (mut read_inputs, mut body, mut n) = (Vec::new(), Enc(Vec::new()), 0u64);
    src.read(eps, &mut read_inputs, &mut |ep| {
        encode_episode(&mut body, &ep);
        n += 1;
        sink(ep)
    })?;
    let bytes = assemble(&read_inputs, n, body.0);
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| IngestError::io(dir, e))?;
    }
    shards::fsio::write_atomic(&path, &bytes)?;
    inputs.extend(read_inputs);
    Ok(())
}

/// The kept inputs and episodes, or `None` (with a warning when the file
/// exists but does not decode) to read the source again.
fn load(path: &Path) -> Option<(Vec<InputFile>, Vec<Episode>)> {
    let bytes = std::fs::read(path).ok()?;
    match decode(&bytes) {
        Ok(v) => Some(v),
        Err(e) => {
            tracing::warn!("{}: {e}: reading the source again", path.display());
            None
        }
    }
}

struct Enc(Vec<u8>);

impl Enc {
    fn u64(&mut self, v: u64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.u64(v.to_bits());
    }
    fn str(&mut self, s: &str) {
        self.u64(s.len() as u64);
        self.0.extend_from_slice(s.as_bytes());
    }
    fn f32s(&mut self, v: &[f32]) {
        self.u64(v.len() as u64);
        for x in v {
            self.0.extend_from_slice(&x.to_bits().to_le_bytes());
        }
    }
}

/// The file: the inputs, then `n` episodes already encoded in `episodes`.
fn assemble(inputs: &[InputFile], n: u64, episodes: Vec<u8>) -> Vec<u8> {
    let mut e = Enc(Vec::with_capacity(episodes.len() + 64));
    e.u64(inputs.len() as u64);
    for i in inputs {
        e.str(&i.path);
        e.u64(i.bytes);
        e.str(&i.xxh3);
    }
    e.u64(n);
    e.0.extend_from_slice(&episodes);
    let payload = e.0;
    let mut out = Vec::with_capacity(payload.len() + 24);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&(payload.len() as u64).to_le_bytes());
    out.extend_from_slice(&payload);
    out.extend_from_slice(&xxhash_rust::xxh3::xxh3_64(&payload).to_le_bytes());
    out
}

fn encode_episode(e: &mut Enc, ep: &Episode) {
    e.u64(ep.index as u64);
    e.str(&ep.file.to_string_lossy());
    e.u64(ep.timestamps.len() as u64);
    ep.timestamps.iter().for_each(|t| e.f64(*t));
    e.f32s(&ep.action);
    e.u64(ep.action_dim as u64);
    e.f32s(&ep.state);
    e.u64(ep.state_dim as u64);
    e.u64(ep.instructions.len() as u64);
    ep.instructions.iter().for_each(|s| e.str(s));
    e.u64(ep.frame_instruction.len() as u64);
    ep.frame_instruction.iter().for_each(|i| e.u64(*i as u64));
    e.u64(ep.segments.len() as u64);
    for s in &ep.segments {
        e.u64(s.start_frame as u64);
        e.u64(s.end_frame as u64);
        e.str(&s.text);
        e.str(s.skill.as_deref().unwrap_or_default());
        e.u64(s.skill.is_some() as u64);
    }
    e.u64(ep.videos.len() as u64);
    for v in &ep.videos {
        e.str(&v.camera);
        e.str(&v.path);
        e.f64(v.time_offset);
        e.f64(v.fps);
        e.u64(v.recorded.len() as u64);
        for r in &v.recorded {
            e.f64(r.time);
            e.u64(r.index as u64);
            e.f64(r.log_time);
        }
    }
    // Counts are integers: JSON holds them exactly.
    e.str(&serde_json::to_string(&ep.counts).expect("counts serialize"));
}

struct Dec<'a> {
    b: &'a [u8],
    at: usize,
}

impl Dec<'_> {
    fn take(&mut self, n: usize) -> Result<&[u8], String> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.b.len());
        let end = end.ok_or_else(|| format!("truncated at byte {}", self.at))?;
        let s = &self.b[self.at..end];
        self.at = end;
        Ok(s)
    }
    fn u64(&mut self) -> Result<u64, String> {
        Ok(u64::from_le_bytes(
            self.take(8)?.try_into().expect("8 bytes"),
        ))
    }
    fn len(&mut self, item: usize) -> Result<usize, String> {
        let n = self.u64()? as usize;
        // A length no file of this size can hold is damage, not a request
        // to allocate.
        match n.checked_mul(item.max(1)) {
            Some(total) if total <= self.b.len() - self.at => Ok(n),
            _ => Err(format!(
                "length {n} at byte {} is past the end",
                self.at - 8
            )),
        }
    }
    fn f64(&mut self) -> Result<f64, String> {
        Ok(f64::from_bits(self.u64()?))
    }
    fn str(&mut self) -> Result<String, String> {
        let n = self.len(1)?;
        String::from_utf8(self.take(n)?.to_vec()).map_err(|e| e.to_string())
    }
    fn f32s(&mut self) -> Result<Vec<f32>, String> {
        let n = self.len(4)?;
        let raw = self.take(n * 4)?;
        Ok(raw
            .chunks_exact(4)
            .map(|c| f32::from_bits(u32::from_le_bytes(c.try_into().expect("4 bytes"))))
            .collect())
    }
    fn list<T>(
        &mut self,
        item: usize,
        mut f: impl FnMut(&mut Self) -> Result<T, String>,
    ) -> Result<Vec<T>, String> {
        let n = self.len(item)?;
        (0..n).map(|_| f(self)).collect()
    }
}

fn decode(bytes: &[u8]) -> Result<(Vec<InputFile>, Vec<Episode>), String> {
    if bytes.len() < 24 || &bytes[..8] != MAGIC {
        return Err("not a kept-episodes file".into());
    }
    let n = u64::from_le_bytes(bytes[8..16].try_into().expect("8 bytes")) as usize;
    if n != bytes.len() - 24 {
        return Err(format!("payload of {n} bytes in a file of {}", bytes.len()));
    }
    let payload = &bytes[16..16 + n];
    let stored = u64::from_le_bytes(bytes[16 + n..].try_into().expect("8 bytes"));
    if xxhash_rust::xxh3::xxh3_64(payload) != stored {
        return Err("checksum mismatch".into());
    }
    let mut d = Dec { b: payload, at: 0 };
    let inputs = d.list(24, |d| {
        Ok(InputFile {
            path: d.str()?,
            bytes: d.u64()?,
            xxh3: d.str()?,
        })
    })?;
    let episodes = d.list(8, decode_episode)?;
    if d.at != payload.len() {
        return Err(format!(
            "{} bytes after the last episode",
            payload.len() - d.at
        ));
    }
    Ok((inputs, episodes))
}

fn decode_episode(d: &mut Dec) -> Result<Episode, String> {
    Ok(Episode {
        index: d.u64()? as i64,
        file: PathBuf::from(d.str()?),
        timestamps: d.list(8, Dec::f64)?,
        action: d.f32s()?,
        action_dim: d.u64()? as usize,
        state: d.f32s()?,
        state_dim: d.u64()? as usize,
        instructions: d.list(8, Dec::str)?,
        frame_instruction: d.list(8, |d| Ok(d.u64()? as u32))?,
        segments: d.list(40, |d| {
            let (start_frame, end_frame, text) = (d.u64()? as usize, d.u64()? as usize, d.str()?);
            let (skill, has) = (d.str()?, d.u64()? == 1);
            Ok(Segment {
                start_frame,
                end_frame,
                text,
                skill: has.then_some(skill),
            })
        })?,
        videos: d.list(40, |d| {
            Ok(VideoStream {
                camera: d.str()?,
                path: d.str()?,
                time_offset: d.f64()?,
                fps: d.f64()?,
                recorded: d.list(24, |d| {
                    Ok(RecordedFrame {
                        time: d.f64()?,
                        index: d.u64()? as i64,
                        log_time: d.f64()?,
                    })
                })?,
            })
        })?,
        counts: serde_json::from_str(&d.str()?).map_err(|e| e.to_string())?,
        timing: Vec::new(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episode() -> Episode {
        Episode {
            index: -3,
            file: PathBuf::from("rec/a.mcap"),
            timestamps: vec![0.0, 0.1, 0.30000000000000004],
            action: vec![1.5, f32::MIN_POSITIVE, -0.0, 3.0, 4.0, 5.0],
            action_dim: 2,
            state: vec![],
            state_dim: 0,
            instructions: vec!["pick".into(), "place".into()],
            frame_instruction: vec![0, 0, 1],
            segments: vec![Segment {
                start_frame: 0,
                end_frame: 2,
                text: "reach".into(),
                skill: None,
            }],
            videos: vec![VideoStream {
                camera: "/cam".into(),
                path: "rec/a.mcap#/cam".into(),
                time_offset: 0.0,
                fps: 30.0,
                recorded: vec![RecordedFrame {
                    time: 0.05,
                    index: 7,
                    log_time: 1.7e9 + 0.123456789,
                }],
            }],
            counts: [("held_rows".to_string(), [("a".to_string(), 2u64)].into())].into(),
            timing: Vec::new(),
        }
    }

    #[test]
    fn every_field_comes_back_bit_for_bit_and_damage_is_refused() {
        let inputs = vec![InputFile {
            path: "rec/a.mcap".into(),
            bytes: 10,
            xxh3: "00ff".into(),
        }];
        let mut body = Enc(Vec::new());
        encode_episode(&mut body, &episode());
        encode_episode(&mut body, &episode());
        let bytes = assemble(&inputs, 2, body.0);
        let (i, eps) = decode(&bytes).unwrap();
        assert_eq!(i, inputs);
        assert_eq!(eps.len(), 2);
        let (a, b) = (&eps[0], episode());
        assert_eq!(format!("{a:?}"), format!("{b:?}"));
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&a.action), bits(&b.action));
        for cut in [0, 8, 23, bytes.len() - 1] {
            assert!(decode(&bytes[..cut]).is_err(), "cut at {cut}");
        }
        let mut flipped = bytes.clone();
        flipped[40] ^= 1;
        assert_eq!(decode(&flipped).unwrap_err(), "checksum mismatch");
    }
}
