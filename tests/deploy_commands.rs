//! The command lines of `deploy/` run against this build of `wmunit`: every argument list in the
//! manifests, the Dockerfile and the Slurm scripts parses; the evaluation job's shard and merge
//! commands, run exactly as written (paths and indices substituted), give the unsharded report;
//! and, where the validator is installed (CI), every manifest passes the Kubernetes schemas.

#![allow(clippy::unwrap_used)] // helpers of integration tests, not request paths

mod eval_trees;

use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode};

use eval_trees::make_trees;

fn deploy() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy")
}

fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// Every `args: [...]` list of a manifest (written as JSON flow sequences, one per line).
fn manifest_args(path: &Path) -> Vec<Vec<String>> {
    read(path)
        .lines()
        .filter_map(|l| l.trim().strip_prefix("args: "))
        .map(|list| {
            serde_json::from_str(list)
                .unwrap_or_else(|e| panic!("{}: `{list}` is not a JSON list: {e}", path.display()))
        })
        .collect()
}

/// The exec-form `CMD [...]` lists of the Dockerfile.
fn dockerfile_cmds() -> Vec<Vec<String>> {
    read(&deploy().join("Dockerfile"))
        .lines()
        .filter_map(|l| l.strip_prefix("CMD "))
        .map(|list| serde_json::from_str(list).unwrap())
        .collect()
}

/// The `srun wmunit ...` line of a Slurm script, split as the shell would (double quotes only),
/// with `${NAME}` and `$NAME` replaced from `vars`.
fn slurm_command(path: &Path, vars: &[(&str, &str)]) -> Vec<String> {
    let text = read(path);
    let line = text
        .lines()
        .find_map(|l| l.strip_prefix("srun wmunit "))
        .unwrap_or_else(|| panic!("{}: no `srun wmunit` line", path.display()));
    let mut line = line.to_string();
    for (k, v) in vars {
        line = line
            .replace(&format!("${{{k}}}"), v)
            .replace(&format!("${k}"), v);
    }
    assert!(!line.contains('$'), "unsubstituted variable in `{line}`");
    let mut words = Vec::new();
    let (mut word, mut quoted) = (String::new(), false);
    for ch in line.chars() {
        match ch {
            '"' => quoted = !quoted,
            ' ' if !quoted => {
                if !word.is_empty() {
                    words.push(std::mem::take(&mut word));
                }
            }
            c => word.push(c),
        }
    }
    if !word.is_empty() {
        words.push(word);
    }
    words
}

fn with_program(args: &[String]) -> Vec<String> {
    std::iter::once("wmunit".to_string())
        .chain(args.iter().cloned())
        .collect()
}

fn run(args: &[String]) -> ExitCode {
    wmunit_cli::main_with_args(with_program(args))
}

fn k8s_files() -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(deploy().join("k8s"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "yaml"))
        .collect();
    files.sort();
    files
}

#[test]
fn every_command_line_in_deploy_parses() {
    let mut lines = dockerfile_cmds();
    assert!(!lines.is_empty(), "the Dockerfile has an exec-form CMD");
    for f in k8s_files() {
        // The Job controller's index, as Kubernetes expands it.
        lines.extend(manifest_args(&f).into_iter().map(|args| {
            args.into_iter()
                .map(|a| a.replace("$(JOB_COMPLETION_INDEX)", "0"))
                .collect::<Vec<_>>()
        }));
    }
    for script in ["eval-array.sbatch", "eval-merge.sbatch"] {
        lines.push(slurm_command(
            &deploy().join("slurm").join(script),
            &[
                ("PRED", "p"),
                ("REF", "r"),
                ("REPORTS", "out"),
                ("SLURM_ARRAY_TASK_ID", "0"),
            ],
        ));
    }
    lines.push(slurm_command(
        &deploy().join("slurm/train.sbatch"),
        &[
            ("DATA", "d"),
            ("WEIGHTS", "w"),
            ("CKPT", "c"),
            ("CACHE", "/tmp/cache"),
            ("MASTER", "node1:29500"),
        ],
    ));
    // The Deployment, the evaluation and training jobs, the three Slurm steps and the
    // Dockerfile's CMDs.
    assert!(lines.len() >= 8, "{lines:?}");
    for args in &lines {
        if let Err(e) = wmunit_cli::check_args(with_program(args)) {
            panic!("`wmunit {}` does not parse:\n{e}", args.join(" "));
        }
    }
}

/// The ENTRYPOINT is the binary, so CMD and the manifests' args are its arguments.
#[test]
fn the_image_runs_wmunit_as_a_non_root_user() {
    let text = read(&deploy().join("Dockerfile"));
    assert!(text.contains("ENTRYPOINT [\"wmunit\"]"));
    assert!(text.contains("USER 10001"));
    assert!(text.contains("cargo build --release --locked -p wmunit-cli"));
    // The weights go where the binary looks for them (bin/../share/wmunit/weights).
    assert!(text.contains("/usr/local/share/wmunit/weights"));
    assert!(text.contains("/usr/local/bin/wmunit"));
}

/// Substitutes the manifests' mount points and the Job controller's index.
fn substitute(args: &[String], data: &Path, reports: &Path, index: usize) -> Vec<String> {
    args.iter()
        .map(|a| {
            a.replace("$(JOB_COMPLETION_INDEX)", &index.to_string())
                .replace("/data", &data.display().to_string())
                .replace("/reports", &reports.display().to_string())
        })
        .collect()
}

fn shard_count(job: &str) -> usize {
    let n = |key: &str| -> usize {
        job.lines()
            .find_map(|l| l.trim().strip_prefix(key))
            .unwrap_or_else(|| panic!("eval-job.yaml has no `{key}`"))
            .trim()
            .parse()
            .unwrap()
    };
    let completions = n("completions:");
    assert_eq!(completions, n("parallelism:"));
    completions
}

#[test]
fn the_evaluation_jobs_run_as_written_and_merge_to_the_unsharded_report() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let (pred, reference) = make_trees(&data, 5, 16);
    let unsharded = dir.path().join("unsharded.json");
    let plain = [
        "eval",
        "--pred",
        pred.to_str().unwrap(),
        "--ref",
        reference.to_str().unwrap(),
        "--out",
        unsharded.to_str().unwrap(),
    ]
    .map(String::from);
    assert_eq!(run(&plain), ExitCode::SUCCESS);
    let want: serde_json::Value = serde_json::from_str(&read(&unsharded)).unwrap();

    // Kubernetes: the Indexed Job's pods, then the merge Job.
    let k8s = deploy().join("k8s");
    let job_text = read(&k8s.join("eval-job.yaml"));
    let n = shard_count(&job_text);
    let [shard_args] = &manifest_args(&k8s.join("eval-job.yaml"))[..] else {
        panic!("eval-job.yaml has one container");
    };
    assert!(shard_args.iter().any(|a| a.ends_with(&format!("/{n}"))));
    let reports = dir.path().join("k8s-reports");
    std::fs::create_dir_all(&reports).unwrap();
    for i in 0..n {
        let args = substitute(shard_args, &data, &reports, i);
        assert_eq!(run(&args), ExitCode::SUCCESS, "wmunit {}", args.join(" "));
    }
    let [merge_args] = &manifest_args(&k8s.join("eval-merge-job.yaml"))[..] else {
        panic!("eval-merge-job.yaml has one container");
    };
    let merge_args = substitute(merge_args, &data, &reports, 0);
    assert_eq!(run(&merge_args), ExitCode::SUCCESS);
    let got: serde_json::Value = serde_json::from_str(&read(&reports.join("report.json"))).unwrap();
    assert_eq!(got, want, "the merged report of the Kubernetes jobs");
    assert!(reports.join("per-video.csv").exists());

    // Slurm: the array's tasks, then the merge step.
    let slurm = deploy().join("slurm");
    let reports = dir.path().join("slurm-reports");
    std::fs::create_dir_all(&reports).unwrap();
    let vars = |task: &'static str| {
        [
            ("PRED", pred.to_str().unwrap().to_string()),
            ("REF", reference.to_str().unwrap().to_string()),
            ("REPORTS", reports.to_str().unwrap().to_string()),
            ("SLURM_ARRAY_TASK_ID", task.to_string()),
        ]
    };
    let array = read(&slurm.join("eval-array.sbatch"));
    assert!(array.contains(&format!("#SBATCH --array=0-{}", n - 1)));
    for task in ["0", "1", "2", "3"].iter().take(n) {
        let v = vars(task);
        let v: Vec<(&str, &str)> = v.iter().map(|(k, x)| (*k, x.as_str())).collect();
        let args = slurm_command(&slurm.join("eval-array.sbatch"), &v);
        assert_eq!(run(&args), ExitCode::SUCCESS, "wmunit {}", args.join(" "));
    }
    let v = vars("0");
    let v: Vec<(&str, &str)> = v.iter().map(|(k, x)| (*k, x.as_str())).collect();
    let args = slurm_command(&slurm.join("eval-merge.sbatch"), &v);
    assert_eq!(run(&args), ExitCode::SUCCESS);
    let got: serde_json::Value = serde_json::from_str(&read(&reports.join("report.json"))).unwrap();
    assert_eq!(got, want, "the merged report of the Slurm jobs");
}

/// `kubernetes-validate --strict` on every manifest (CI installs it from PyPI and sets
/// WMUNIT_KUBERNETES_VALIDATE; elsewhere the test says it was skipped, unless
/// WMUNIT_REQUIRE_KUBERNETES_VALIDATE=1 makes that a failure).
#[test]
fn manifests_pass_the_kubernetes_schemas() {
    let Some(validator) = std::env::var_os("WMUNIT_KUBERNETES_VALIDATE") else {
        assert!(
            std::env::var_os("WMUNIT_REQUIRE_KUBERNETES_VALIDATE").is_none(),
            "WMUNIT_KUBERNETES_VALIDATE must name the kubernetes-validate executable"
        );
        eprintln!("skipped: set WMUNIT_KUBERNETES_VALIDATE to kubernetes-validate's path");
        return;
    };
    let validate = |files: &[PathBuf]| {
        Command::new(&validator)
            .args(["--strict", "--kubernetes-version", "1.37.0"])
            .args(files)
            .output()
            .unwrap()
    };
    // Kustomize's own file is not a Kubernetes resource.
    let files: Vec<PathBuf> = k8s_files()
        .into_iter()
        .filter(|f| !f.ends_with("kustomization.yaml"))
        .collect();
    assert!(files.len() >= 6, "{files:?}");
    let out = validate(&files);
    assert!(
        out.status.success(),
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    // The validator does reject what Kubernetes would: a misspelt field.
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.yaml");
    std::fs::write(
        &bad,
        read(&deploy().join("k8s/service.yaml")).replace("selector:", "selectr:"),
    )
    .unwrap();
    assert!(!validate(&[bad]).status.success());
}
