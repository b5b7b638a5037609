//! Encoding does not depend on candle's matmul thread count.
//!
//! candle reads `RAYON_NUM_THREADS` at every matmul to size gemm's
//! parallelism. gemm splits the output into tiles across threads and never
//! splits the reduction, and the fused kernels combine partial results in a
//! fixed order, so latents (and therefore codes, their signs) must be
//! bit-identical for any thread count. This binary holds a single test
//! because it changes the process environment.

use tokenize::{ActionTokenizer, FactConfig, FactTrainer, SyntheticChunks, TrainConfig};

#[test]
fn latents_are_bit_identical_for_any_matmul_thread_count() {
    let cfg = FactConfig {
        d_model: 64,
        heads: 2,
        enc_layers: 1,
        dec_layers: 1,
        ..FactConfig::default()
    };
    let fact = FactTrainer::new(cfg.clone(), TrainConfig::default(), 5)
        .unwrap()
        .to_fact()
        .unwrap();
    // Enough rows that gemm goes above its threading threshold.
    let data = SyntheticChunks::generate(300, cfg.horizon, cfg.slots, 9, true);
    let mut runs = Vec::new();
    for threads in ["1", "2", "3", "1"] {
        std::env::set_var("RAYON_NUM_THREADS", threads);
        let lat = fact.encode_latents(&data.batch()).unwrap();
        let bits: Vec<u32> = lat.iter().map(|v| v.to_bits()).collect();
        runs.push((threads, bits, fact.encode(&data.batch()).unwrap()));
    }
    for (t, bits, codes) in &runs[1..] {
        assert!(bits == &runs[0].1, "latents differ with {t} threads");
        assert!(codes == &runs[0].2, "codes differ with {t} threads");
    }
}
