//! Bytes to records: the container and encoding readers the sources are
//! built from. Nothing here knows a config or a job; each reader takes a
//! file (or bytes) and returns values or an error naming what is wrong
//! where, checking every length it reads against the bytes that exist.

pub mod columns;
pub mod example_proto;
pub mod hdf5;
pub mod tfrecord;
pub mod video;
