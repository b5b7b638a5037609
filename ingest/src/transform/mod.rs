//! What every source shares once episodes are read: resampling recordings
//! onto a grid, the statistics accumulators behind `stats.json`, the per-episode
//! quality measures behind `quality.json`, and the chunking that scatters an episode into the unified slots.

pub mod chunking;
pub mod quality;
pub mod resample;
pub mod stats;
