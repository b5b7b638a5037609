//! The jobs of this crate: `pipeline ingest` (statistics, quantiles and
//! chunk passes over one unit plan), `pipeline ingest-vqa` and
//! `pipeline make-embodied-vqa`.

pub mod embodied;
pub mod frames;
pub mod ingest;
pub mod reasoning;
pub mod vqa;
