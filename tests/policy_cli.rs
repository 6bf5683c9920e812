#![allow(clippy::unwrap_used)]
//! Policies through the real CLI: `wmunit eval policy` in the simulator (the policies' true
//! success rates must be ordered as designed, and the detector must agree with the truth) and in
//! a tiny random world model in-process and through a server, and `wmunit interact` against a
//! real server.

mod serve_support;

use std::path::Path;
use std::process::ExitCode;

use serve_support::TestServer;
use wmunit_server::ServerConfig;

fn generate(out: &Path, size: &str, episodes: usize, split: &str) {
    let args = [
        "wmunit",
        "data",
        "gen",
        "--out",
        out.to_str().unwrap(),
        "--embodiment",
        "humanoid",
        "--episodes",
        &episodes.to_string(),
        "--seed",
        "3",
        "--split",
        split,
        "--size",
        size,
    ];
    assert_eq!(wmunit_cli::main_with_args(args), ExitCode::SUCCESS);
}

fn report(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn rate(r: &serde_json::Value, policy: &str, key: &str) -> f64 {
    let row = r["policies"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["policy"] == policy)
        .unwrap();
    row[key]["rate"].as_f64().unwrap()
}

#[test]
fn the_simulator_ranks_the_policies_as_designed() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("test");
    generate(&data, "64x64", 24, "test");
    let out = dir.path().join("sim.json");
    let args = [
        "wmunit",
        "eval",
        "policy",
        "--sim-only",
        "--data",
        data.to_str().unwrap(),
        "--episodes",
        "24",
        "--out",
        out.to_str().unwrap(),
    ];
    assert_eq!(wmunit_cli::main_with_args(args), ExitCode::SUCCESS);
    let r = report(&out);
    assert_eq!(r["episodes"], 24);
    assert!(r["spearman"].is_null(), "no world model, no correlation");
    let (scripted, lazy) = (
        rate(&r, "scripted", "simulator"),
        rate(&r, "lazy", "simulator"),
    );
    assert!(scripted >= 0.6, "the demonstrator succeeds in {scripted}");
    assert!(lazy <= 0.25, "the lazy policy succeeds in {lazy}");
    for p in r["policies"].as_array().unwrap() {
        let agree = p["detector_agreement"].as_f64().unwrap();
        assert!(agree >= 0.9, "{}: detector agrees in {agree}", p["policy"]);
    }
    // Bad input: an unknown policy, and a folder that is not a benchmark dataset.
    let bad = |extra: &[&str]| {
        let mut a = vec!["wmunit", "eval", "policy", "--sim-only"];
        a.extend_from_slice(extra);
        wmunit_cli::main_with_args(a)
    };
    assert_ne!(
        bad(&["--data", data.to_str().unwrap(), "--policy", "fast"]),
        ExitCode::SUCCESS
    );
    let empty = dir.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    assert_ne!(bad(&["--data", empty.to_str().unwrap()]), ExitCode::SUCCESS);
}

#[test]
fn policies_run_in_a_world_model_in_process_and_through_a_server() {
    let s = TestServer::start(ServerConfig {
        max_sessions: 3,
        ..ServerConfig::default()
    });
    let dir = s.dir.path();
    let data = dir.join("test32");
    generate(&data, "32x32", 4, "test");
    let ckpt = dir.join("tiny");
    let run = |target: [&str; 2], out: &Path| {
        let args = [
            "wmunit",
            "eval",
            "policy",
            target[0],
            target[1],
            "--data",
            data.to_str().unwrap(),
            "--episodes",
            "4",
            "--chunks",
            "2",
            "--steps",
            "1",
            "--policy",
            "scripted,lazy",
            "--out",
            out.to_str().unwrap(),
        ];
        assert_eq!(wmunit_cli::main_with_args(args), ExitCode::SUCCESS);
        report(out)
    };
    let local = run(
        ["--checkpoint", ckpt.to_str().unwrap()],
        &dir.join("local.json"),
    );
    // A picture per policy: per episode, the simulator's row above the world model's, each the
    // first frame and every chunk's last.
    let strips = dir.join("strips");
    let out = dir.join("strips.json");
    let with_strips = [
        "wmunit",
        "eval",
        "policy",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--data",
        data.to_str().unwrap(),
        "--episodes",
        "2",
        "--chunks",
        "2",
        "--steps",
        "1",
        "--policy",
        "lazy",
        "--out",
        out.to_str().unwrap(),
        "--strips",
        strips.to_str().unwrap(),
    ];
    assert_eq!(wmunit_cli::main_with_args(with_strips), ExitCode::SUCCESS);
    let png = image::open(strips.join("lazy.png")).unwrap();
    assert_eq!(
        (png.width(), png.height()),
        (3 * (32 + 2), 2 * 2 * (32 + 2))
    );
    // Through the server: 4 episodes in groups of its 3 sessions.
    let remote = run(["--server", &s.url], &dir.join("remote.json"));
    for r in [&local, &remote] {
        assert_eq!(r["policies"].as_array().unwrap().len(), 2);
        for p in r["policies"].as_array().unwrap() {
            assert_eq!(p["world_model"]["episodes"], 4, "{r}");
        }
        assert!(r["mean_abs_difference"].as_f64().is_some());
    }
    // The same model, seeds and policies: the same verdicts in-process and served.
    assert_eq!(local["policies"], remote["policies"]);
    let m = s.metrics();
    assert_eq!((m.sessions_opened, m.sessions_completed), (8, 8), "{m:?}");
}

#[test]
fn wmunit_interact_runs_a_policy_against_the_server() {
    let s = TestServer::start(ServerConfig::default());
    let dir = s.dir.path();
    let data = dir.join("test32");
    generate(&data, "32x32", 2, "test");
    let out = dir.join("interact.gif");
    let json = dir.join("interact.json");
    let args = [
        "wmunit",
        "interact",
        "--server",
        &s.url,
        "--data",
        data.to_str().unwrap(),
        "--episode",
        "1",
        "--chunks",
        "3",
        "--steps",
        "1",
        "--out",
        out.to_str().unwrap(),
        "--report",
        json.to_str().unwrap(),
    ];
    assert_eq!(wmunit_cli::main_with_args(args), ExitCode::SUCCESS);
    let video = wmunit_video::read_video(&out).unwrap();
    let horizon = s.info().horizon as usize;
    assert_eq!(video.len(), 1 + 3 * horizon);
    let r = report(&json);
    let chunks = r["chunks"].as_array().unwrap();
    assert_eq!(chunks.len(), 3);
    for (k, c) in chunks.iter().enumerate() {
        assert_eq!(c["index"], k);
        assert_eq!(c["actions"].as_array().unwrap().len(), horizon * 5);
        assert!(c["round_trip_ms"].as_f64().unwrap() >= c["compute_ms"].as_f64().unwrap());
    }
    assert_eq!(s.metrics().sessions_completed, 1);
    // An episode the dataset does not have.
    let mut bad = args;
    bad[7] = "5";
    assert_ne!(wmunit_cli::main_with_args(bad), ExitCode::SUCCESS);
}
