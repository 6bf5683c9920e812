#![allow(clippy::unwrap_used)]
//! The server driven by a client nobody here wrote: Python grpcio with stubs generated from
//! `proto/` by grpcio-tools, plus grpcio's health and reflection clients
//! (`tests/python/grpc_client_test.py`), and the closed-loop Interact example users get
//! (`clients/python/interact_example.py --check`).
//!
//! Needs a Python with `tests/python/requirements.txt` installed: `$WMUNIT_PYTHON`, else
//! `python3`. Where it is missing the test is skipped with a message, unless
//! `WMUNIT_REQUIRE_PYTHON_GRPC=1` (set by `.ci/run`, which installs it), where it fails.

mod serve_support;

use std::path::Path;
use std::process::Command;

use serve_support::TestServer;
use serve_support::pki::Pki;
use wmunit_server::{Auth, OpenService, ServerConfig};

const CLIENT_TEST: &str = "tests/python/grpc_client_test.py";

fn python() -> String {
    std::env::var("WMUNIT_PYTHON").unwrap_or_else(|_| "python3".into())
}

fn python_has_grpc(python: &str) -> Result<(), String> {
    match Command::new(python)
        .args([
            "-c",
            "import grpc, grpc_tools, grpc_health, grpc_reflection",
        ])
        .output()
    {
        Ok(o) if o.status.success() => Ok(()),
        Ok(o) => Err(String::from_utf8_lossy(&o.stderr)
            .lines()
            .last()
            .unwrap_or("import failed")
            .to_string()),
        Err(e) => Err(format!("cannot run `{python}`: {e}")),
    }
}

/// Runs `script` (from the repository root) against the server at `server` (host:port) with
/// `extra` arguments, or skips (see the module docs).
/// Runs a Python client against the server; `false` when it was skipped (no grpcio, and
/// `WMUNIT_REQUIRE_PYTHON_GRPC` unset), so the caller checks nothing the script would have done.
fn run_script(test: &str, script: &str, server: &str, extra: &[&std::ffi::OsStr]) -> bool {
    let py = python();
    if let Err(why) = python_has_grpc(&py) {
        let msg = format!(
            "Python grpcio client not available ({why}); install it with \
             `python3 -m venv .venv && .venv/bin/pip install -r tests/python/requirements.txt` \
             and set WMUNIT_PYTHON=.venv/bin/python"
        );
        assert!(
            std::env::var("WMUNIT_REQUIRE_PYTHON_GRPC").as_deref() != Ok("1"),
            "{msg}"
        );
        eprintln!("SKIPPED {test}: {msg}");
        return false;
    }
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut cmd = Command::new(&py);
    cmd.arg(root.join(script))
        .args(["--server", server])
        .arg("--proto-dir")
        .arg(root.join("proto"))
        .args(extra);
    let out = cmd.output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "the Python client failed:\n{stdout}\n{stderr}"
    );
    assert!(stdout.contains("passed, 0 failed"), "{stdout}");
    eprintln!("{stdout}");
    true
}

#[test]
fn python_grpcio_client_drives_the_server() {
    let s = TestServer::start(ServerConfig::default());
    let server = s.url.trim_start_matches("http://").to_string();
    run_script(
        "python_grpcio_client_drives_the_server",
        CLIENT_TEST,
        &server,
        &[],
    );
    s.shutdown();
}

#[test]
fn python_interact_example_runs_a_closed_loop_session() {
    let s = TestServer::start(ServerConfig::default());
    let server = s.url.trim_start_matches("http://").to_string();
    let ran = run_script(
        "python_interact_example_runs_a_closed_loop_session",
        "clients/python/interact_example.py",
        &server,
        &[
            "--chunks".as_ref(),
            "3".as_ref(),
            "--steps".as_ref(),
            "2".as_ref(),
            "--check".as_ref(),
        ],
    );
    let m = s.metrics();
    if ran {
        assert_eq!((m.sessions_completed, m.sessions_invalid), (1, 1), "{m:?}");
    }
    s.shutdown();
}

/// The same client over TLS (a CA made at test time) with a bearer token; it also checks that a
/// call without the token is UNAUTHENTICATED while health answers.
#[test]
fn python_grpcio_client_connects_over_tls_with_a_token() {
    let dir = tempfile::tempdir().unwrap();
    let pki = Pki::write(dir.path());
    let token = dir.path().join("token.txt");
    std::fs::write(&token, "py-token-1\n").unwrap();
    let s = TestServer::start(ServerConfig {
        tls: Some(pki.server_tls(false)),
        auth: Some(
            Auth::from_file(&token, vec![OpenService::Health, OpenService::Reflection]).unwrap(),
        ),
        ..ServerConfig::default()
    });
    let port = s.url.rsplit(':').next().unwrap().to_string();
    run_script(
        "python_grpcio_client_connects_over_tls_with_a_token",
        CLIENT_TEST,
        &format!("localhost:{port}"),
        &[
            "--tls-ca".as_ref(),
            pki.ca.as_os_str(),
            "--token-file".as_ref(),
            token.as_os_str(),
        ],
    );
    s.shutdown();
}
