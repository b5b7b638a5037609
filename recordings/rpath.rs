// Shared by recordings/build.rs, ingest/build.rs and the root build.rs (see their docs).

use std::path::{Path, PathBuf};
use std::process::Command;

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-env-changed=PYO3_PYTHON");
    println!("cargo:rerun-if-env-changed=CARGO_FEATURE_PYTHON");
    if std::env::var_os("CARGO_FEATURE_PYTHON").is_none() {
        return;
    }
    let python = std::env::var("PYO3_PYTHON").unwrap_or_else(|_| "python3".to_string());
    let out = Command::new(&python)
        .args([
            "-c",
            "import sys, sysconfig; print(sysconfig.get_config_var('LIBDIR') or ''); print(sys.base_prefix)",
        ])
        .output();
    match out {
        Ok(o) if o.status.success() => {
            let text = String::from_utf8_lossy(&o.stdout).to_string();
            let mut lines = text.lines().map(str::trim);
            let libdir = lines.next().unwrap_or("");
            if !libdir.is_empty() {
                println!("cargo:rustc-link-arg=-Wl,-rpath,{libdir}");
                println!("cargo:rustc-env=PIPELINE_LIBPYTHON_DIR={libdir}");
            }
            // The standard library that goes with that libpython: the
            // embedded interpreter's home unless PYTHONHOME says otherwise.
            if let Some(home) = lines.next().filter(|h| !h.is_empty()) {
                println!("cargo:rustc-env=PIPELINE_PYTHON_HOME={home}");
            }
        }
        _ => println!("cargo:warning=could not ask {python} for its LIBDIR; no rpath set"),
    }
    record_venv();
}

/// Records the project venv this build belongs to (`PIPELINE_VENV` as
/// `scripts/env.sh` sets or derives it) as `PIPELINE_BUILD_VENV`, so the
/// binary finds `rosbags` and numpy without the variable being set at run
/// time.
fn record_venv() {
    println!("cargo:rerun-if-env-changed=PIPELINE_VENV");
    println!("cargo:rerun-if-env-changed=XDG_CACHE_HOME");
    let manifest = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap_or_default());
    let parent = manifest.parent().unwrap_or(Path::new("")).to_path_buf();
    let found = [manifest, parent]
        .into_iter()
        .find(|d| d.join("scripts/env.sh").is_file());
    let Some(root) = found else {
        return;
    };
    println!(
        "cargo:rerun-if-changed={}",
        root.join("requirements.txt").display()
    );
    println!(
        "cargo:rerun-if-changed={}",
        root.join("scripts/env.sh").display()
    );
    let out = Command::new("bash")
        .current_dir(&root)
        .args([
            "-c",
            "source scripts/env.sh >/dev/null && printf %s \"$PIPELINE_VENV\"",
        ])
        .output();
    match out {
        Ok(o) if o.status.success() && !o.stdout.is_empty() => {
            let venv = String::from_utf8_lossy(&o.stdout).to_string();
            println!("cargo:rustc-env=PIPELINE_BUILD_VENV={venv}");
        }
        _ => println!(
            "cargo:warning=could not read PIPELINE_VENV from scripts/env.sh; the binary will \
             need PIPELINE_VENV set to find rosbags"
        ),
    }
}
