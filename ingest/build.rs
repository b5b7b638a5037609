//! `ingest`'s test binaries reach libpython through `recordings`' pyo3, but
//! link arguments do not cross package boundaries, so the same rpath is set
//! here (recordings/build.rs says why it matters).

include!("../recordings/rpath.rs");
