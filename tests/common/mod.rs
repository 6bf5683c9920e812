//! Helpers shared by the training tests.
#![allow(dead_code)]

use std::path::Path;
use std::process::ExitCode;

/// `wmunit data gen` of `episodes` tabletop episodes of `embodiment` (`human` or `humanoid`)
/// into `out`, from `seed`, of the test split with `test`.
pub fn generate_tabletop(out: &str, embodiment: &str, episodes: usize, test: bool, seed: u64) {
    let (episodes, seed) = (episodes.to_string(), seed.to_string());
    let mut args = vec![
        "wmunit",
        "data",
        "gen",
        "--out",
        out,
        "--embodiment",
        embodiment,
        "--episodes",
        &episodes,
        "--seed",
        &seed,
    ];
    if test {
        args.extend(["--split", "test"]);
    }
    assert_eq!(
        wmunit_cli::main_with_args(args.iter().copied()),
        ExitCode::SUCCESS,
        "data gen {embodiment} into {out}"
    );
}

/// Recursive copy of a checkpoint directory.
pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), target).unwrap();
        }
    }
}

/// Every tensor of a safetensors file as (name, bytes), in name order (burn's writer does not
/// keep the metadata order stable, so files are compared tensor by tensor).
pub fn tensor_bytes(file: &Path) -> Vec<(String, Vec<u8>)> {
    let bytes = std::fs::read(file).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut out: Vec<(String, Vec<u8>)> = st
        .tensors()
        .into_iter()
        .map(|(name, view)| (name, view.data().to_vec()))
        .collect();
    out.sort();
    out
}
