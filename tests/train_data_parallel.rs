#![allow(clippy::unwrap_used)]
//! `wmunit train wm` data-parallel through the real CLI: two ranks (here two threads of this
//! process, talking TCP through --master on 127.0.0.1) train from the same --init checkpoint and
//! end with the weights of the single-process run of the same global batch, within float
//! tolerance; bad rank settings are refused before anything trains.

mod common;

use std::process::ExitCode;

fn run(args: &[&str]) -> ExitCode {
    wmunit_cli::main_with_args(std::iter::once("wmunit").chain(args.iter().copied()))
}

/// Every f32 tensor of a safetensors file, by name.
fn weights(path: &std::path::Path) -> Vec<(String, Vec<f32>)> {
    common::tensor_bytes(path)
        .into_iter()
        .map(|(name, bytes)| {
            let v = bytes
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            (name, v)
        })
        .collect()
}

/// The largest |a − b| / (|b| + mean |b| of its tensor) over two checkpoints' tensors (the
/// tensor's scale keeps near-zero entries from dominating).
fn max_relative_difference(a: &[(String, Vec<f32>)], b: &[(String, Vec<f32>)]) -> f64 {
    assert_eq!(a.len(), b.len());
    let mut worst = 0.0f64;
    for ((na, va), (nb, vb)) in a.iter().zip(b) {
        assert_eq!(na, nb);
        let scale = vb.iter().map(|v| f64::from(v.abs())).sum::<f64>() / vb.len().max(1) as f64;
        for (x, y) in va.iter().zip(vb) {
            worst = worst.max(f64::from((x - y).abs()) / (f64::from(y.abs()) + scale + 1e-12));
        }
    }
    worst
}

#[test]
fn two_ranks_train_like_one_process() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    common::generate_tabletop(&p("human"), "human", 2, false, 3);
    let ae = [
        "train",
        "autoencoder",
        "--data",
        &p("human"),
        "--out",
        &p("ae"),
        "--steps",
        "1",
        "--batch",
        "2",
    ];
    assert_eq!(run(&ae), ExitCode::SUCCESS);
    let (data, ae_dir, cache) = (p("human"), p("ae"), p("cache"));
    let train = |out: &str, steps: &str, extra: &[&str]| {
        let mut args = vec![
            "train",
            "wm",
            "--data",
            &data,
            "--autoencoder",
            &ae_dir,
            "--cond",
            "raw",
            "--out",
            out,
            "--steps",
            steps,
            "--batch",
            "4",
            "--hidden",
            "32",
            "--depth",
            "1",
            "--heads",
            "2",
            "--lr",
            "1e-2",
            "--ema",
            "0",
            "--seed",
            "2",
            "--context-noise",
            "0.2",
            "--log-every",
            "1",
            "--latent-cache",
            &cache,
        ];
        args.extend(extra);
        run(&args)
    };
    let base = p("base");
    assert_eq!(train(&base, "1", &[]), ExitCode::SUCCESS);
    let single = p("single");
    assert_eq!(train(&single, "3", &["--init", &base]), ExitCode::SUCCESS);

    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let master = format!("127.0.0.1:{port}");
    let dp = p("dp");
    let codes: Vec<ExitCode> = std::thread::scope(|s| {
        let handles: Vec<_> = ["0", "1"]
            .into_iter()
            .map(|rank| {
                let (dp, base, master) = (&dp, &base, &master);
                let train = &train;
                s.spawn(move || {
                    train(
                        dp,
                        "3",
                        &[
                            "--init",
                            base,
                            "--world-size",
                            "2",
                            "--rank",
                            rank,
                            "--master",
                            master,
                            "--join-timeout-s",
                            "60",
                        ],
                    )
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    assert_eq!(codes, vec![ExitCode::SUCCESS; 2]);
    let file = |d: &str| dir.path().join(d).join("model.safetensors");
    let (a, b, start) = (
        weights(&file("dp")),
        weights(&file("single")),
        weights(&file("base")),
    );
    let worst = max_relative_difference(&a, &b);
    assert!(
        max_relative_difference(&b, &start) > 0.0,
        "the three steps changed nothing"
    );
    eprintln!("data-parallel vs single process: largest relative difference {worst:.2e}");
    assert!(worst < 1e-3, "{worst}");

    // Refused before training: no --master, a rank outside the world, a global batch smaller
    // than the world.
    for extra in [
        &["--world-size", "2"][..],
        &["--world-size", "2", "--rank", "2", "--master", &master],
        &["--rank", "1"],
        &["--world-size", "8", "--rank", "1", "--master", &master],
    ] {
        assert_ne!(train(&p("bad"), "1", extra), ExitCode::SUCCESS, "{extra:?}");
    }
}

/// Every `*dropout*` number of a JSON config set to 0.
fn without_dropout(v: &mut serde_json::Value) {
    match v {
        serde_json::Value::Object(m) => {
            for (k, x) in m.iter_mut() {
                if k.contains("dropout") && x.is_number() {
                    *x = serde_json::json!(0.0);
                } else {
                    without_dropout(x);
                }
            }
        }
        serde_json::Value::Array(a) => a.iter_mut().for_each(without_dropout),
        _ => {}
    }
}

#[test]
fn two_ranks_train_the_tokenizer_like_one_process() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    common::generate_tabletop(&p("human"), "human", 2, false, 4);
    let data = p("human");
    let train = |out: &str, steps: &str, extra: &[&str]| {
        let mut args = vec![
            "train",
            "tokenizer",
            "--data",
            &data,
            "--out",
            out,
            "--steps",
            steps,
            "--batch",
            "4",
            "--seed",
            "1",
            "--log-every",
            "1",
        ];
        args.extend(extra);
        run(&args)
    };
    // Dropout draws differ between processes; without it the two runs must agree.
    assert_eq!(train(&p("probe"), "1", &[]), ExitCode::SUCCESS);
    let mut cfg: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("probe/config.json")).unwrap(),
    )
    .unwrap();
    without_dropout(&mut cfg);
    std::fs::write(dir.path().join("cfg.json"), cfg.to_string()).unwrap();
    let base = p("base");
    assert_eq!(
        train(&base, "1", &["--config", &p("cfg.json")]),
        ExitCode::SUCCESS
    );
    for d in ["single", "dp"] {
        common::copy_dir(
            dir.path().join("base").as_path(),
            dir.path().join(d).as_path(),
        );
    }
    assert_eq!(train(&p("single"), "3", &["--resume"]), ExitCode::SUCCESS);
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let master = format!("127.0.0.1:{port}");
    let dp = p("dp");
    let codes: Vec<ExitCode> = std::thread::scope(|s| {
        let handles: Vec<_> = ["0", "1"]
            .into_iter()
            .map(|rank| {
                let (dp, master, train) = (&dp, &master, &train);
                s.spawn(move || {
                    train(
                        dp,
                        "3",
                        &[
                            "--resume",
                            "--world-size",
                            "2",
                            "--rank",
                            rank,
                            "--master",
                            master,
                        ],
                    )
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    assert_eq!(codes, vec![ExitCode::SUCCESS; 2]);
    let file = |d: &str| dir.path().join(d).join("model.safetensors");
    let (a, b) = (weights(&file("dp")), weights(&file("single")));
    let worst = max_relative_difference(&a, &b);
    let changed = max_relative_difference(&b, &weights(&file("base"))) > 0.0;
    eprintln!(
        "tokenizer, data-parallel vs single process: largest relative difference {worst:.2e}"
    );
    assert!(worst < 1e-3, "{worst}");
    assert!(changed, "two more steps changed nothing");
}
