//! Where the binary looks for its shipped weights, and the error when they are not there. The
//! cases with WMUNIT_WEIGHTS_DIR set run in a child process (this test binary again), so no
//! other test sees the variable.

#![allow(clippy::unwrap_used)] // helpers of integration tests, not request paths

use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode};
use wmunit_metrics::weights::{shipped, weights_dirs};

const CHILD: &str = "WMUNIT_WEIGHTS_LOOKUP_CHILD";

fn repo_weights() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("weights")
}

/// Runs [`explicit_folder_child`] with WMUNIT_WEIGHTS_DIR = `dir`, expecting `case`.
fn child(dir: &Path, case: &str) {
    let out = Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "explicit_folder_child", "--nocapture"])
        .env(CHILD, case)
        .env("WMUNIT_WEIGHTS_DIR", dir)
        .output()
        .unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{case}:\n{text}");
    assert!(
        text.contains("1 passed"),
        "{case}: the child test did not run:\n{text}"
    );
}

#[test]
fn weights_are_found_in_the_documented_places_or_the_error_lists_them() {
    if std::env::var_os(CHILD).is_some() {
        return;
    }
    // No variable: beside the executable, its share/ prefix, then the source tree (found).
    let dirs = weights_dirs();
    let exe_dir = std::env::current_exe()
        .unwrap()
        .parent()
        .unwrap()
        .to_path_buf();
    assert_eq!(dirs[0], exe_dir.join("weights"));
    assert_eq!(
        dirs[1],
        exe_dir
            .join("..")
            .join("share")
            .join("wmunit")
            .join("weights")
    );
    let found = shipped("lpips_alex.safetensors").unwrap();
    assert_eq!(
        found.canonicalize().unwrap(),
        repo_weights()
            .join("lpips_alex.safetensors")
            .canonicalize()
            .unwrap()
    );
    let empty = tempfile::tempdir().unwrap();
    child(empty.path(), "missing");
    child(&repo_weights(), "present");
}

#[test]
fn explicit_folder_child() {
    let Some(case) = std::env::var_os(CHILD) else {
        return;
    };
    let dir = PathBuf::from(std::env::var_os("WMUNIT_WEIGHTS_DIR").unwrap());
    // An explicit folder is the only place looked in.
    assert_eq!(weights_dirs(), vec![dir.clone()]);
    if case == "missing" {
        let err = shipped("wm-unit-tabletop").unwrap_err();
        assert!(err.contains("wm-unit-tabletop"), "{err}");
        assert!(err.contains(&dir.display().to_string()), "{err}");
        assert!(err.contains("WMUNIT_WEIGHTS_DIR"), "{err}");
        // A command that needs a shipped checkpoint fails instead of guessing.
        assert_ne!(
            wmunit_cli::main_with_args(["wmunit", "bench", "rollout", "--chunks", "1"]),
            ExitCode::SUCCESS
        );
    } else {
        assert_eq!(
            shipped("i3d_kinetics400.safetensors").unwrap(),
            dir.join("i3d_kinetics400.safetensors")
        );
    }
}
