//! FACT CPU benchmark: `cargo bench -p tokenize --bench fact_bench`
//! (add `-- --quick` for a short run).
//!
//! Reports encode/decode throughput, their achieved matmul GFLOP/s (FLOPs
//! counted analytically from the architecture) against a plain large matmul
//! measured in the same run (the roofline ratio), and the training step time
//! of the fused implementation against the same model built from plain candle
//! primitives (`Composite`) and with a per-head attention loop (`Naive`).

use std::time::Instant;

use candle_core::{Device, Tensor};
use tokenize::{ActionTokenizer, FactConfig, FactTrainer, Kernels, SyntheticChunks, TrainConfig};

fn best_of<F: FnMut()>(reps: usize, mut f: F) -> f64 {
    let mut best = f64::INFINITY;
    for _ in 0..reps {
        let t0 = Instant::now();
        f();
        best = best.min(t0.elapsed().as_secs_f64());
    }
    best
}

fn matmul_gflops(m: usize, k: usize, n: usize, reps: usize) -> f64 {
    let dev = Device::Cpu;
    let a = Tensor::randn(0f32, 1.0, (m, k), &dev).unwrap();
    let b = Tensor::randn(0f32, 1.0, (k, n), &dev).unwrap();
    let _ = a.matmul(&b).unwrap();
    let t = best_of(reps, || {
        let _ = a.matmul(&b).unwrap();
    });
    2.0 * (m * k * n) as f64 / t / 1e9
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let quick = args.iter().any(|a| a == "--quick");
    // `--kernels fused,naive` restricts the implementations measured.
    let only: Option<String> = args
        .iter()
        .position(|a| a == "--kernels")
        .and_then(|i| args.get(i + 1).cloned());
    let reps = if quick { 2 } else { 5 };
    let cfg = FactConfig::default();
    let train_bs = 64;
    println!(
        "FACT bench: H={} S={} L={} Dbits={} d={} heads={} layers enc/dec={}/{} threads={}",
        cfg.horizon,
        cfg.slots,
        cfg.code_len,
        cfg.code_bits,
        cfg.d_model,
        cfg.heads,
        cfg.enc_layers,
        cfg.dec_layers,
        rayon::current_num_threads()
    );
    println!(
        "RAYON_NUM_THREADS={} (on a shared 2-vCPU box, =1 avoids pool oversubscription)",
        std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "unset".into())
    );

    let peak = matmul_gflops(1024, 1024, 1024, reps);
    let model_mm = matmul_gflops(
        (cfg.horizon + cfg.code_len) * train_bs,
        cfg.d_model,
        cfg.d_model * cfg.mlp_ratio,
        reps,
    );

    let trainer = FactTrainer::new(cfg.clone(), TrainConfig::default(), 0).unwrap();
    let n_enc = if quick { 256 } else { 1024 };
    let n_dec = if quick { 64 } else { 256 };
    let data = SyntheticChunks::generate(n_enc, cfg.horizon, cfg.slots, 1, true);
    let mut rows: Vec<(String, String, String, String)> = Vec::new();
    let mut fused_train = 0.0;
    for k in [Kernels::Fused, Kernels::Composite, Kernels::Naive] {
        if let Some(o) = &only {
            if !o.to_lowercase().contains(&format!("{k:?}").to_lowercase()) {
                continue;
            }
        }
        let mut fact = trainer.to_fact().unwrap();
        fact.set_kernels(k);
        let _ = fact.encode(&data.batch()).unwrap();
        let te = best_of(reps, || {
            let _ = fact.encode(&data.batch()).unwrap();
        });
        let codes = fact.encode(&data.batch()).unwrap();
        let codes = &codes[..n_dec];
        let td = best_of(reps.min(3), || {
            let _ = fact.decode(codes, 0).unwrap();
        });
        let enc_gf = n_enc as f64 * cfg.encode_flops() / te / 1e9;
        let dec_gf = n_dec as f64 * cfg.decode_steps as f64 * cfg.velocity_flops() / td / 1e9;
        rows.push((
            format!("encode [{k:?}]"),
            format!("{:.0} chunks/s", n_enc as f64 / te),
            format!("{enc_gf:.2}"),
            format!("{:.1}%", 100.0 * enc_gf / peak),
        ));
        rows.push((
            format!("decode {} steps [{k:?}]", cfg.decode_steps),
            format!("{:.0} chunks/s", n_dec as f64 / td),
            format!("{dec_gf:.2}"),
            format!("{:.1}%", 100.0 * dec_gf / peak),
        ));

        // Training step (forward + backward + AdamW) on a batch of 64.
        let batch = SyntheticChunks::generate(train_bs, cfg.horizon, cfg.slots, 2, true);
        let mut tr = FactTrainer::new(cfg.clone(), TrainConfig::default(), 0).unwrap();
        tr.set_kernels(k).unwrap();
        tr.step(&batch.batch()).unwrap();
        let steps = if quick { 2 } else { 4 };
        let ts = best_of(steps, || {
            tr.step(&batch.batch()).unwrap();
        });
        // Training matmul FLOPs ~= 3x forward (forward + two backward matmuls).
        let train_gf =
            3.0 * train_bs as f64 * (cfg.encode_flops() + cfg.velocity_flops()) / ts / 1e9;
        if k == Kernels::Fused {
            fused_train = ts;
        }
        rows.push((
            format!("train step bs={train_bs} [{k:?}]"),
            format!(
                "{:.0} ms ({:.2}x fused)",
                ts * 1e3,
                if fused_train > 0.0 {
                    ts / fused_train
                } else {
                    1.0
                }
            ),
            format!("{train_gf:.2}"),
            format!("{:.1}%", 100.0 * train_gf / peak),
        ));
    }

    println!();
    println!(
        "plain matmul 1024^3: {peak:.1} GFLOP/s; model-shaped matmul [{}x{}]x[{}x{}]: {model_mm:.1} GFLOP/s",
        (cfg.horizon + cfg.code_len) * train_bs,
        cfg.d_model,
        cfg.d_model,
        cfg.d_model * cfg.mlp_ratio
    );
    println!(
        "analytic matmul MFLOP per chunk: encode {:.1}, decoder eval {:.1} (x{} Euler steps)",
        cfg.encode_flops() / 1e6,
        cfg.velocity_flops() / 1e6,
        cfg.decode_steps
    );
    println!();
    println!(
        "| {:<32} | {:<24} | {:>8} | {:>9} |",
        "what", "throughput / time", "GFLOP/s", "roofline"
    );
    println!("|{:-<34}|{:-<26}|{:->10}|{:->11}|", "", "", "", "");
    for (a, b, c, d) in rows {
        println!("| {a:<32} | {b:<24} | {c:>8} | {d:>9} |");
    }
}
