//! Shared by the interop integration tests (included with `#[path]`): runs a script of
//! tests/python with python3 and fails with the install hint when python3 or the reference
//! packages are missing. These tests never skip silently; CI installs tests/requirements.txt.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;

pub fn script(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/python")
        .join(name)
}

/// Runs `python3 tests/python/<name> args..` and returns its stdout; panics with the script's
/// output when it fails.
pub fn run_python(name: &str, args: &[&std::ffi::OsStr]) -> String {
    let out = Command::new("python3")
        .arg(script(name))
        .args(args)
        .output()
        .unwrap_or_else(|e| {
            panic!("cannot run python3 ({e}): install Python 3 and run `pip install -r tests/requirements.txt`")
        });
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    if out.status.code() == Some(3) {
        panic!("{stderr}\nrun `pip install -r tests/requirements.txt`");
    }
    assert!(
        out.status.success(),
        "{name} failed ({}):\n--- stdout\n{stdout}\n--- stderr\n{stderr}",
        out.status
    );
    stdout
}
