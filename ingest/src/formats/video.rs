//! What a video file holds, asked of ffmpeg: the stream's size and rate
//! from its header, its frame count from a packet pass (`-c copy`, no
//! decoding), and whether chosen frames decode. `pipeline validate` uses it
//! to find videos that are truncated, undecodable, or at another rate than
//! the dataset says, by default without decoding every frame (the sampled
//! decode is two frames per file; a full decode is asked for).

use std::path::Path;
use std::process::Command;

/// A video stream's header as ffmpeg reads it.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoHeader {
    pub codec: String,
    pub pix_fmt: String,
    pub width: u64,
    pub height: u64,
    /// The stream's nominal rate (`30 fps` in ffmpeg's stream line; 0 when
    /// it gives none).
    pub fps: f64,
}

/// A video stream and how many frames it holds.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoProbe {
    pub header: VideoHeader,
    /// Video packets, each one frame.
    pub frames: u64,
}

/// The header of the first video stream of `path` (`ffmpeg -i`, nothing
/// decoded); the error is ffmpeg's complaint.
pub fn header(ffmpeg: &Path, path: &Path) -> Result<VideoHeader, String> {
    let out = Command::new(ffmpeg)
        .args(["-hide_banner", "-nostdin", "-i"])
        .arg(path)
        .output()
        .map_err(|e| format!("cannot run {}: {e}", ffmpeg.display()))?;
    let log = String::from_utf8_lossy(&out.stderr);
    stream_header(&log).ok_or_else(|| format!("no video stream: {}", last_line(&log)))
}

/// Header and frame count of the first video stream of `path`; the error
/// is ffmpeg's first line of complaint.
pub fn probe(ffmpeg: &Path, path: &Path) -> Result<VideoProbe, String> {
    let out = Command::new(ffmpeg)
        .args(["-hide_banner", "-nostdin", "-i"])
        .arg(path)
        .args(["-map", "0:v:0", "-c", "copy", "-f", "null", "-"])
        .output()
        .map_err(|e| format!("cannot run {}: {e}", ffmpeg.display()))?;
    let log = String::from_utf8_lossy(&out.stderr);
    if !out.status.success() {
        return Err(complaint(&log));
    }
    let header =
        stream_header(&log).ok_or_else(|| format!("no video stream: {}", complaint(&log)))?;
    let frames = log
        .rsplit("frame=")
        .next()
        .filter(|_| log.contains("frame="))
        .and_then(|r| r.split_whitespace().next()?.parse().ok())
        .ok_or_else(|| format!("ffmpeg counted no frames: {}", last_line(&log)))?;
    Ok(VideoProbe { header, frames })
}

fn last_line(log: &str) -> &str {
    log.lines()
        .rev()
        .map(str::trim)
        .find(|l| !l.is_empty())
        .unwrap_or("")
}

/// Whether the frame at `seconds` decodes (ffmpeg exits cleanly and says
/// nothing at `-v error`).
pub fn decodes_at(ffmpeg: &Path, path: &Path, seconds: f64) -> Result<(), String> {
    decodes(ffmpeg, path, Some(seconds))
}

/// Whether every frame decodes.
pub fn decodes_all(ffmpeg: &Path, path: &Path) -> Result<(), String> {
    decodes(ffmpeg, path, None)
}

fn decodes(ffmpeg: &Path, path: &Path, at: Option<f64>) -> Result<(), String> {
    let mut cmd = Command::new(ffmpeg);
    cmd.args(["-v", "error", "-nostdin"]);
    if let Some(t) = at {
        cmd.args(["-ss", &format!("{t:.6}")]);
    }
    cmd.arg("-i").arg(path).args(["-map", "0:v:0"]);
    if at.is_some() {
        cmd.args(["-frames:v", "1"]);
    }
    let out = cmd
        .args(["-f", "null", "-"])
        .output()
        .map_err(|e| format!("cannot run {}: {e}", ffmpeg.display()))?;
    let log = String::from_utf8_lossy(&out.stderr);
    if out.status.success() && log.trim().is_empty() {
        Ok(())
    } else {
        Err(complaint(&log))
    }
}

/// ffmpeg's first line, without the `[decoder @ 0x...]` prefixes (they
/// hold addresses, which would make reports differ between runs).
fn complaint(log: &str) -> String {
    let mut line = log
        .lines()
        .map(str::trim)
        .find(|l| !l.is_empty())
        .unwrap_or("ffmpeg failed without a message");
    while let Some(rest) = line
        .strip_prefix('[')
        .and_then(|l| l.split_once("] "))
        .filter(|(tag, _)| tag.contains(" @ "))
        .map(|(_, r)| r)
    {
        line = rest;
    }
    line.to_string()
}

/// The first `Stream #...: Video: <codec> (...), <pix_fmt>(...), WxH ...,
/// N fps, ...` line of ffmpeg's log.
fn stream_header(log: &str) -> Option<VideoHeader> {
    let line = log
        .lines()
        .find(|l| l.trim_start().starts_with("Stream #") && l.contains("Video: "))?;
    let parts = top_level_commas(line.split_once("Video: ")?.1);
    let codec = parts.first()?.split_whitespace().next()?.to_string();
    let pix_fmt = parts.get(1)?.trim().split('(').next()?.trim().to_string();
    let (width, height) = parts.iter().skip(1).find_map(|p| {
        let (w, h) = p.split_whitespace().next()?.split_once('x')?;
        Some((w.parse().ok()?, h.parse().ok()?))
    })?;
    let fps = parts
        .iter()
        .find_map(|p| p.trim().strip_suffix(" fps")?.trim().parse::<f64>().ok())
        .unwrap_or(0.0);
    Some(VideoHeader {
        codec,
        pix_fmt,
        width,
        height,
        fps,
    })
}

/// Split at commas outside parentheses and brackets.
fn top_level_commas(s: &str) -> Vec<&str> {
    let (mut out, mut depth, mut start) = (Vec::new(), 0i32, 0usize);
    for (i, c) in s.char_indices() {
        match c {
            '(' | '[' => depth += 1,
            ')' | ']' => depth -= 1,
            ',' if depth == 0 => {
                out.push(&s[start..i]);
                start = i + 1;
            }
            _ => {}
        }
    }
    out.push(&s[start..]);
    out
}

#[cfg(test)]
mod tests {
    #[test]
    fn ffmpegs_log_is_read() {
        let log = "Input #0, mov,mp4,m4a,3gp,3g2,mj2, from 'e.mp4':\n  \
            Stream #0:0[0x1](und): Video: av1 (Main) (av01 / 0x31307661), yuv420p(tv), 640x480 [SAR 1:1 DAR 4:3], 2317 kb/s, 29.97 fps, 30 tbr, 15360 tbn (default)\n\
            frame=  100 fps=0.0 q=-1.0 size=N/A\rframe=  393 fps=0.0 q=-1.0 Lsize=N/A time=00:00:13.10\n";
        let p = super::stream_header(log).unwrap();
        assert_eq!(
            (
                p.codec.as_str(),
                p.pix_fmt.as_str(),
                p.width,
                p.height,
                p.fps
            ),
            ("av1", "yuv420p", 640, 480, 29.97)
        );
        let h = super::stream_header(
            "  Stream #0:0: Video: h264 (High) (avc1 / 0x31637661), yuv420p(progressive), 1280x720 [SAR 1:1 DAR 16:9], 30 fps",
        )
        .unwrap();
        assert_eq!(
            (h.codec.as_str(), h.width, h.height, h.fps),
            ("h264", 1280, 720, 30.0)
        );
        assert_eq!(
            super::complaint("\n[in#0 @ 0x55dde7804080] moov atom not found\n"),
            "moov atom not found"
        );
    }
}
