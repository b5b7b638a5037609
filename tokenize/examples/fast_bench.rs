//! Rust side of `bench/fast_bench.sh`: fits FAST and PCA+PQ (L = 16,
//! K = 4096) on the train split of a chunk dataset, then times encode and
//! decode of every chunk (FAST, uniform binning and PCA+PQ) on one thread
//! and on all cores. Writes the active-slot chunks as `.npy` and the PCA+PQ
//! model for the Python references and prints one JSON object.
//!
//! Usage: fast_bench CHUNKS_DIR WORK_DIR

use std::path::Path;
use std::time::Instant;

use tokenize::baselines::{Binning, Fast, FastConfig, Pq, PqConfig};
use tokenize::{ActionTokenizer, ChunkDataset, OwnedChunks};

fn write_npy_f32(path: &Path, shape: [usize; 3], c: &OwnedChunks, active: &[usize]) {
    let mut header = format!(
        "{{'descr': '<f4', 'fortran_order': False, 'shape': ({}, {}, {}), }}",
        shape[0], shape[1], shape[2]
    );
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    for row in c.actions.chunks_exact(c.slots) {
        for &j in active {
            bytes.extend_from_slice(&row[j].to_le_bytes());
        }
    }
    std::fs::write(path, bytes).expect("write npy");
}

fn timed<T>(f: impl FnOnce() -> T) -> (T, f64) {
    let t = Instant::now();
    let v = f();
    (v, t.elapsed().as_secs_f64())
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() != 3 {
        return Err("usage: fast_bench CHUNKS_DIR WORK_DIR".into());
    }
    let (chunks_dir, work) = (Path::new(&args[1]), Path::new(&args[2]));
    let set = ChunkDataset::open(chunks_dir)?.load()?;
    let split = set.split(0.2);
    let (mut train, mut all) = (OwnedChunks::default(), OwnedChunks::default());
    set.gather(&split.train, &mut train);
    set.gather(&(0..set.len()).collect::<Vec<_>>(), &mut all);

    let cfg = FastConfig::default();
    let (fast, fit_s) = timed(|| Fast::fit(&cfg, &train.batch()));
    let fast = fast?;
    let bin = Binning::fit(256, &train.batch())?;
    let (pq, pq_fit_s) = timed(|| Pq::fit(&PqConfig::default(), &train.batch()));
    let pq = pq?;
    pq.save(&work.join("pq"))?;
    let active = fast.active_slots().to_vec();
    write_npy_f32(
        &work.join("train.npy"),
        [train.n, set.horizon, active.len()],
        &train,
        &active,
    );
    write_npy_f32(
        &work.join("all.npy"),
        [all.n, set.horizon, active.len()],
        &all,
        &active,
    );

    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut runs = Vec::new();
    for threads in [1, cores] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()?;
        let r = pool.install(|| -> Result<serde_json::Value, tokenize::TokenizeError> {
            let (codes, enc_s) = timed(|| fast.encode(&all.batch()));
            let codes = codes?;
            let (dec, dec_s) = timed(|| fast.decode_detailed(&codes));
            let failed = dec?.1.iter().filter(|&&f| f).count();
            let (bcodes, benc_s) = timed(|| bin.encode(&all.batch()));
            let bcodes = bcodes?;
            let (bdec, bdec_s) = timed(|| bin.decode(&bcodes, 0));
            bdec?;
            let (pcodes, penc_s) = timed(|| pq.encode(&all.batch()));
            let pcodes = pcodes?;
            let (pdec, pdec_s) = timed(|| pq.decode(&pcodes, 0));
            pdec?;
            Ok(serde_json::json!({
                "threads": threads,
                "fast_encode_s": enc_s,
                "fast_decode_s": dec_s,
                "fast_tokens": codes.iter().map(Vec::len).sum::<usize>(),
                "fast_decode_failures": failed,
                "binning_encode_s": benc_s,
                "binning_decode_s": bdec_s,
                "pq_encode_s": penc_s,
                "pq_decode_s": pdec_s,
            }))
        })?;
        runs.push(r);
    }
    let out = serde_json::json!({
        "chunks": all.n,
        "train_chunks": train.n,
        "horizon": set.horizon,
        "active_dims": active.len(),
        "vocab_size": fast.vocab_size(),
        "fast_fit_s": fit_s,
        "pq_fit_s": pq_fit_s,
        "runs": runs,
    });
    println!("{out}");
    Ok(())
}
