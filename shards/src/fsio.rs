//! Crash-safe file primitives shared by the shard writer and the job runner.
//!
//! Every file this system publishes goes through `*.tmp` + fsync + rename +
//! directory fsync: after a power cut or SIGKILL a reader sees either the old
//! file, the complete new one, or nothing — never a torn write.

use std::fs::{self, File};
use std::io::{self, Write};
use std::path::{Path, PathBuf};

use crate::ShardError;

/// The temporary name a file is written under before it is published.
pub fn tmp_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(".tmp");
    path.with_file_name(name)
}

/// Write `bytes` to `path` atomically (tmp, fsync, rename, fsync dir).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), ShardError> {
    let tmp = tmp_path(path);
    let res = (|| -> io::Result<()> {
        let mut f = File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        Ok(())
    })();
    if let Err(e) = res {
        let _ = fs::remove_file(&tmp);
        return Err(ShardError::io(&tmp, e));
    }
    crate::crash::point("atomic.before_rename");
    fs::rename(&tmp, path).map_err(|e| ShardError::io(path, e))?;
    crate::crash::point("atomic.after_rename");
    sync_dir(path.parent().unwrap_or(Path::new(".")))
}

/// Rename a fully written and synced temporary file onto its final name and
/// make the rename itself durable.
pub fn publish(tmp: &Path, path: &Path) -> Result<(), ShardError> {
    fs::rename(tmp, path).map_err(|e| ShardError::io(path, e))?;
    sync_dir(path.parent().unwrap_or(Path::new(".")))
}

/// fsync a directory so that renames and creations inside it survive a crash.
pub fn sync_dir(dir: &Path) -> Result<(), ShardError> {
    let dir = if dir.as_os_str().is_empty() {
        Path::new(".")
    } else {
        dir
    };
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(|e| ShardError::io(dir, e))
}

/// Remove `*.tmp` files left in `dir` by an interrupted writer. Returns how
/// many were removed.
pub fn remove_stale_tmp(dir: &Path) -> Result<usize, ShardError> {
    let mut n = 0;
    let entries = match fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(0),
        Err(e) => return Err(ShardError::io(dir, e)),
    };
    for entry in entries {
        let entry = entry.map_err(|e| ShardError::io(dir, e))?;
        let p = entry.path();
        if p.extension().is_some_and(|x| x == "tmp") {
            fs::remove_file(&p).map_err(|e| ShardError::io(&p, e))?;
            n += 1;
        }
    }
    Ok(n)
}

/// Remove the shard files (`*.parquet`) and their temporaries in `dir`
/// whose names start with `prefix`: what a work unit clears before it
/// rewrites its shards, so a redone unit never leaves stale parts behind.
pub fn remove_shards_with_prefix(dir: &Path, prefix: &str) -> Result<(), ShardError> {
    let entries = match fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(ShardError::io(dir, e)),
    };
    for entry in entries {
        let p = entry.map_err(|e| ShardError::io(dir, e))?.path();
        let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
        let is_shard = name.ends_with(".parquet") || name.ends_with(".parquet.tmp");
        if is_shard && name.starts_with(prefix) {
            fs::remove_file(&p).map_err(|e| ShardError::io(&p, e))?;
        }
    }
    Ok(())
}

/// xxh3-64 and size of a file, streamed so memory stays bounded.
pub fn file_xxh3(path: &Path) -> Result<(u64, String), ShardError> {
    use std::io::Read;
    let mut f = File::open(path).map_err(|e| ShardError::io(path, e))?;
    let mut h = xxhash_rust::xxh3::Xxh3::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut total = 0u64;
    loop {
        let n = f.read(&mut buf).map_err(|e| ShardError::io(path, e))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
        total += n as u64;
    }
    Ok((total, format!("{:016x}", h.digest())))
}

/// A `Write` adapter that hashes and counts what passes through it, so a
/// shard's checksum is known the moment it is closed, without a second read.
pub struct HashingWriter<W: Write> {
    inner: W,
    hasher: xxhash_rust::xxh3::Xxh3,
    bytes: u64,
}

impl<W: Write> HashingWriter<W> {
    pub fn new(inner: W) -> Self {
        HashingWriter {
            inner,
            hasher: xxhash_rust::xxh3::Xxh3::new(),
            bytes: 0,
        }
    }
    /// (inner writer, bytes written, xxh3 hex)
    pub fn finish(self) -> (W, u64, String) {
        (
            self.inner,
            self.bytes,
            format!("{:016x}", self.hasher.digest()),
        )
    }
}

impl<W: Write> Write for HashingWriter<W> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.hasher.update(&buf[..n]);
        self.bytes += n as u64;
        Ok(n)
    }
    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()
    }
}
