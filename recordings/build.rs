//! With feature `python`, records the directory of the libpython that pyo3
//! links against as an rpath, so test and benchmark binaries load that
//! library and not another Python of the same version on the system
//! library path (whose standard library and prefix would not match the
//! project venv's). The interpreter is chosen as pyo3 chooses it:
//! `PYO3_PYTHON`, else `python3` on `PATH`.

include!("rpath.rs");
