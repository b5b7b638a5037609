//! The jobs of this crate: `pipeline ingest` (quality, statistics,
//! quantiles and chunk passes over one unit plan, recordings' episodes kept between
//! them), `pipeline ingest-vqa`, `pipeline make-embodied-vqa`,
//! `pipeline make-eriq` and `pipeline frames`.

pub mod embodied;
pub(crate) mod episode_cache;
pub mod frames;
pub mod ingest;
pub mod quality;
pub mod reasoning;
pub mod vqa;
