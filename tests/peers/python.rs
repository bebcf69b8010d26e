//! The Python client's own suite (`clients/python/tests`, pytest) against the real binary, in a
//! venv the test makes under the target directory: `python3 -m venv`, then pytest (pinned) and
//! the client itself installed with pip, as a user would (`pip install ./clients/python`).
//!
//! Outside CI, a machine without Python 3 (or without a package index to install pytest from)
//! skips the suite and says so loudly; under `CI=true` that is a failure.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;

const PYTEST: &str = "pytest==9.2.0";

fn skip_or_fail(why: &str) {
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!("the Python client suite cannot run under CI: {why}");
    }
    let bar = "!".repeat(78);
    // Straight to stderr: the harness captures the output of passing tests.
    let _ = writeln!(
        std::io::stderr(),
        "\n{bar}\n!! SKIPPED: the Python client suite ({why}).\n\
         !! The Python client was NOT tested. Install python3 with venv and pip to run it.\n{bar}\n"
    );
}

fn run(cmd: &mut Command) -> Result<(), String> {
    let out = cmd.output().map_err(|e| format!("{cmd:?}: {e}"))?;
    if out.status.success() {
        return Ok(());
    }
    Err(format!(
        "{cmd:?} failed ({}):\n{}{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    ))
}

/// The venv with pytest and the client from this tree, made or refreshed.
fn venv(root: &Path) -> Result<PathBuf, String> {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("python-venv");
    let python = dir.join("bin").join("python");
    if !python.is_file() {
        run(Command::new("python3").args(["-m", "venv"]).arg(&dir))?;
    }
    let pip = |args: &[&str]| {
        run(Command::new(&python)
            .args(["-m", "pip", "install", "-q", "--disable-pip-version-check"])
            .args(args))
    };
    pip(&[PYTEST])?;
    // Reinstalled every run, so the suite tests this tree's client, not an earlier one.
    let client = root.join("clients").join("python");
    pip(&[
        "--force-reinstall",
        "--no-deps",
        client.to_str().expect("utf-8 path"),
    ])?;
    Ok(python)
}

#[test]
fn python_client_suite_passes_against_the_real_server() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    if Command::new("python3").arg("--version").output().is_err() {
        return skip_or_fail("python3 not found");
    }
    let python = match venv(root) {
        Ok(p) => p,
        Err(e) => return skip_or_fail(&format!("the venv could not be set up: {e}")),
    };
    let out = Command::new(python)
        .args(["-m", "pytest", "-q", "-p", "no:cacheprovider"])
        .arg(root.join("clients").join("python").join("tests"))
        .env("SLAMD_BIN", env!("CARGO_BIN_EXE_slamd"))
        .output()
        .expect("run pytest");
    let text =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    println!("{text}");
    assert!(out.status.success(), "pytest failed:\n{text}");
    assert!(
        text.contains(" passed") && !text.contains(" skipped"),
        "pytest ran no test or skipped some:\n{text}"
    );
}
