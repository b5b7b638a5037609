//! The `rosbags` Python library, embedded (feature `python`).
//!
//! Two uses: older `.db3` bags carry no message definitions, and `rosbags`
//! ships typestores of every ROS distribution from which definitions can be
//! generated; and `rosbags` is the independent decoder the native readers
//! are checked against ([`rosbags_decode_all`]). The interpreter is the one
//! the crate was built against (its path is baked in as an rpath by
//! `build.rs`); the project venv's site-packages (`PIPELINE_VENV`,
//! `VIRTUAL_ENV` or the venv of `PIPELINE_PYTHON`, else the venv the build
//! was made for, which `build.rs` records) is added to `sys.path` because
//! an embedded interpreter does not activate a venv by itself. Without a
//! venv the first use fails with the places searched and the commands that
//! create one, instead of a bare `No module named 'numpy'`. The interpreter
//! starts with the home of the Python the build linked against (see
//! `start_interpreter`), so which `python3` is on `PATH` at run time does
//! not matter.

use pyo3::prelude::*;
use pyo3::sync::PyOnceLock;
use pyo3::types::PyModule;
use std::ffi::CString;
use std::path::{Path, PathBuf};

use super::{DefinitionSource, RosError};

/// The canonical renderer shared with the oracle test's script, so the
/// in-process and subprocess paths cannot drift apart.
const DUMP_PY: &str = include_str!("../../tests/python/rosbags_dump.py");

/// Where the project venv is looked for, in order: the variables a shell
/// that sourced `scripts/env.sh` (or activated a venv) has, then the venv
/// the binary was built with (`PIPELINE_BUILD_VENV`, recorded by
/// `build.rs`). Each entry: (what names it, the venv root).
fn venv_candidates() -> Vec<(String, PathBuf)> {
    let mut out = Vec::new();
    for var in ["PIPELINE_VENV", "VIRTUAL_ENV"] {
        if let Some(v) = std::env::var_os(var) {
            out.push((var.to_string(), PathBuf::from(v)));
        }
    }
    if let Some(p) = std::env::var_os("PIPELINE_PYTHON") {
        if let Some(root) = Path::new(&p).parent().and_then(Path::parent) {
            out.push(("PIPELINE_PYTHON".to_string(), root.to_path_buf()));
        }
    }
    if let Some(v) = option_env!("PIPELINE_BUILD_VENV") {
        out.push(("the build's venv".to_string(), PathBuf::from(v)));
    }
    out
}

/// `lib/python*/site-packages` folders of a venv root, sorted.
fn site_dirs(root: &Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(root.join("lib")) else {
        return Vec::new();
    };
    let mut found: Vec<PathBuf> = entries
        .filter_map(|e| e.ok())
        .map(|e| e.path().join("site-packages"))
        .filter(|p| p.is_dir())
        .collect();
    found.sort();
    found
}

/// `site-packages` folders of the project venv: those of the variables'
/// venvs, or, when none of them has any, those of the build's venv.
fn venv_site_dirs() -> Vec<PathBuf> {
    let cands = venv_candidates();
    let (env, build): (Vec<_>, Vec<_>) = cands
        .iter()
        .partition(|(what, _)| what.as_str() != "the build's venv");
    let mut out: Vec<PathBuf> = Vec::new();
    for (_, root) in env {
        for p in site_dirs(root) {
            if !out.contains(&p) {
                out.push(p);
            }
        }
    }
    if out.is_empty() {
        for (_, root) in build {
            out.extend(site_dirs(root));
        }
    }
    out
}

/// What an import failure of `rosbags` or numpy needs to say: where the
/// venv was looked for, which one was used, and the commands that fix it.
fn venv_help(e: &PyErr, py: Python<'_>) -> String {
    let used = venv_site_dirs();
    let mut build_unused = false;
    let looked: Vec<String> = venv_candidates()
        .iter()
        .map(|(what, root)| {
            let dirs = site_dirs(root);
            let state = if dirs.is_empty() {
                "no lib/python*/site-packages"
            } else if dirs.iter().any(|d| used.contains(d)) {
                "used"
            } else {
                build_unused = true;
                "not used: a variable above names a venv"
            };
            format!("{what} = {} ({state})", root.display())
        })
        .collect();
    let looked = if looked.is_empty() {
        "nowhere: PIPELINE_VENV, VIRTUAL_ENV and PIPELINE_PYTHON are unset and the binary was \
         built without scripts/env.sh"
            .to_string()
    } else {
        looked.join("; ")
    };
    let req = Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map(|d| d.join("requirements.txt").display().to_string())
        .unwrap_or_else(|| "requirements.txt".to_string());
    let unset = if build_unused {
        "unset PIPELINE_VENV, VIRTUAL_ENV and PIPELINE_PYTHON to use the build's venv, or "
    } else {
        ""
    };
    format!(
        "{} (the Python packages come from the project venv; looked in: {looked}). To fix: \
         {unset}run scripts/setup.sh in the source tree (it creates the venv this binary was \
         built for), or create one with `python3 -m venv DIR && DIR/bin/pip install -r {req}` \
         and `export PIPELINE_VENV=DIR`",
        e.value(py)
    )
}

/// Starts the embedded interpreter with the home (standard library) of the
/// Python the build linked against, unless `PYTHONHOME` is set. Without
/// this, CPython derives its home from the `python3` first on `PATH`, which
/// in another shell (cron, a plain `env -i`, a conda env) can be a different
/// installation whose compiled modules do not match the linked libpython.
/// Every entry point calls it before attaching; pyo3 then finds the
/// interpreter running and leaves it alone.
fn start_interpreter() {
    static START: std::sync::Once = std::sync::Once::new();
    START.call_once(|| {
        let home = option_env!("PIPELINE_PYTHON_HOME")
            .filter(|h| std::env::var_os("PYTHONHOME").is_none() && Path::new(h).is_dir())
            .and_then(|h| CString::new(h).ok());
        let Some(home) = home else {
            return;
        };
        // SAFETY: the interpreter is not running (checked first, and no
        // other thread of this crate attaches before `START` completes);
        // the config is initialized by CPython before use and cleared after.
        unsafe {
            if pyo3::ffi::Py_IsInitialized() != 0 {
                return;
            }
            let mut config = std::mem::MaybeUninit::<pyo3::ffi::PyConfig>::uninit();
            pyo3::ffi::PyConfig_InitPythonConfig(config.as_mut_ptr());
            let mut config = config.assume_init();
            // As pyo3's own start: no Python signal handlers, no argv.
            config.install_signal_handlers = 0;
            config.parse_argv = 0;
            let status =
                pyo3::ffi::PyConfig_SetBytesString(&mut config, &mut config.home, home.as_ptr());
            if pyo3::ffi::PyStatus_Exception(status) == 0 {
                let status = pyo3::ffi::Py_InitializeFromConfig(&config);
                if pyo3::ffi::PyStatus_Exception(status) == 0 {
                    // Release the thread state, as pyo3 does after starting.
                    pyo3::ffi::PyEval_SaveThread();
                }
            }
            pyo3::ffi::PyConfig_Clear(&mut config);
        }
    });
}

fn py_err(path: &Path, e: PyErr) -> RosError {
    RosError::unsupported(path, format!("rosbags: {e}"))
}

/// Adds the venv to `sys.path` once per process.
///
/// Every lazy value here is a [`PyOnceLock`], never a `std::sync::OnceLock`:
/// the initialisers import Python modules, an import can give up the GIL,
/// and a plain once cell would then leave a second attached thread blocked
/// on the cell while holding the GIL the first thread waits for. The
/// Python-aware cell detaches before it blocks.
fn prepare(py: Python<'_>) -> PyResult<()> {
    static DONE: PyOnceLock<Result<(), String>> = PyOnceLock::new();
    let r = DONE.get_or_init(py, || {
        let site = py.import("site").map_err(|e| e.to_string())?;
        for dir in venv_site_dirs() {
            site.call_method1("addsitedir", (dir.to_string_lossy().into_owned(),))
                .map_err(|e| e.to_string())?;
        }
        for module in ["numpy", "rosbags"] {
            py.import(module).map_err(|e| venv_help(&e, py))?;
        }
        Ok(())
    });
    r.clone().map_err(pyo3::exceptions::PyRuntimeError::new_err)
}

fn dump_module(py: Python<'_>) -> PyResult<Bound<'_, PyModule>> {
    static MODULE: PyOnceLock<Py<PyModule>> = PyOnceLock::new();
    let m = MODULE.get_or_try_init(py, || {
        let code = CString::new(DUMP_PY)
            .map_err(|e| pyo3::exceptions::PyValueError::new_err(e.to_string()))?;
        PyModule::from_code(py, &code, c"rosbags_dump.py", c"pipeline_rosbags_dump")
            .map(Bound::unbind)
    })?;
    Ok(m.bind(py).clone())
}

/// A `rosbags` typestore (`ros2_humble`, `ros2_jazzy`, `ros1_noetic`, ...
/// as in `rosbags.typesys.Stores`) as a [`DefinitionSource`].
pub struct RosbagsTypestore {
    distro: String,
    store: Py<PyAny>,
    ros_version: u8,
}

impl RosbagsTypestore {
    pub fn new(distro: &str) -> Result<RosbagsTypestore, RosError> {
        let here = Path::new(distro);
        start_interpreter();
        Python::attach(|py| {
            prepare(py).map_err(|e| py_err(here, e))?;
            let typesys = py.import("rosbags.typesys").map_err(|e| py_err(here, e))?;
            let stores = typesys.getattr("Stores").map_err(|e| py_err(here, e))?;
            let store_enum = stores.call1((distro,)).map_err(|e| py_err(here, e))?;
            let store = typesys
                .getattr("get_typestore")
                .and_then(|f| f.call1((store_enum,)))
                .map_err(|e| py_err(here, e))?;
            Ok(RosbagsTypestore {
                distro: distro.to_string(),
                store: store.unbind(),
                ros_version: if distro.starts_with("ros1") { 1 } else { 2 },
            })
        })
    }

    pub fn distro(&self) -> &str {
        &self.distro
    }
}

impl DefinitionSource for RosbagsTypestore {
    fn definition(&self, msgtype: &str) -> Option<String> {
        let name = super::msgdef::normalize_type_name(msgtype);
        Python::attach(|py| {
            let kwargs = pyo3::types::PyDict::new(py);
            kwargs.set_item("ros_version", self.ros_version).ok()?;
            let r = self
                .store
                .bind(py)
                .call_method("generate_msgdef", (name,), Some(&kwargs))
                .ok()?;
            let (text, _md5): (String, String) = r.extract().ok()?;
            Some(text)
        })
    }
}

/// Every message of `bag`, decoded by `rosbags` and rendered as canonical
/// JSON (the form of [`super::Value::to_canonical_json`]), in log-time
/// order: `(topic, log_time, json)`. A bag `rosbags` cannot open, or any
/// topic it cannot decode, is an error carrying the Python message.
pub fn rosbags_decode_all(bag: &Path) -> Result<Vec<(String, u64, String)>, RosError> {
    start_interpreter();
    Python::attach(|py| {
        prepare(py).map_err(|e| py_err(bag, e))?;
        let m = dump_module(py).map_err(|e| py_err(bag, e))?;
        let r = m
            .getattr("dump")
            .and_then(|f| f.call1((bag.to_string_lossy().into_owned(),)))
            .map_err(|e| py_err(bag, e))?;
        type Rows = Vec<(String, u64, String)>;
        let (rows, failed): (Rows, std::collections::BTreeMap<String, String>) =
            r.extract().map_err(|e| py_err(bag, e))?;
        if let Some((topic, err)) = failed.into_iter().next() {
            return Err(RosError::unsupported(
                bag,
                format!("rosbags cannot decode topic {topic}: {err}"),
            ));
        }
        Ok(rows)
    })
}
