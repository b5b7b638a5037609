//! The `pipeline` binary and the integration tests reach libpython through
//! `recordings`'s pyo3, but link arguments do not cross package boundaries, so
//! the same rpath to the libpython pyo3 links against is set here (see
//! recordings/build.rs for why it matters).

include!("recordings/rpath.rs");
