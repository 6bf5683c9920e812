//! Every file shipped under `weights/` has an entry in `weights/MANIFEST` whose SHA-256 and size
//! match the bytes, and every entry names a file that is there.

#![allow(clippy::unwrap_used)] // a test over the repository's own files

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

fn weights_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("weights")
}

/// `file → (sha256, size)` from the MANIFEST's `file:`, `sha256:` and `size:` lines.
fn entries(text: &str) -> BTreeMap<String, (String, u64)> {
    let mut out = BTreeMap::new();
    let mut file: Option<String> = None;
    let mut sha: Option<String> = None;
    for line in text.lines() {
        let value = |key: &str| line.strip_prefix(key).map(|v| v.trim().to_string());
        if let Some(f) = value("file:") {
            file = Some(f);
            sha = None;
        } else if let Some(s) = value("sha256:") {
            sha = Some(s);
        } else if let Some(size) = value("size:") {
            let size = size.trim_end_matches("bytes").trim().parse().unwrap();
            let f = file.take().expect("size: without a file: above it");
            let s = sha.take().unwrap_or_else(|| panic!("{f}: no sha256 line"));
            assert!(
                out.insert(f.clone(), (s, size)).is_none(),
                "{f} listed twice"
            );
        }
    }
    out
}

fn files(dir: &Path, root: &Path, out: &mut Vec<String>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            files(&p, root, out);
        } else {
            out.push(
                p.strip_prefix(root)
                    .unwrap()
                    .to_string_lossy()
                    .replace('\\', "/"),
            );
        }
    }
}

#[test]
fn manifest_lists_every_shipped_file_with_its_hash() {
    let root = weights_dir();
    let listed = entries(&std::fs::read_to_string(root.join("MANIFEST")).unwrap());
    let mut present = Vec::new();
    files(&root, &root, &mut present);
    present.retain(|f| f != "MANIFEST");
    for f in &present {
        assert!(listed.contains_key(f), "weights/{f} has no MANIFEST entry");
    }
    for (f, (sha, size)) in &listed {
        let bytes = std::fs::read(root.join(f))
            .unwrap_or_else(|e| panic!("MANIFEST lists weights/{f}, which cannot be read: {e}"));
        assert_eq!(bytes.len() as u64, *size, "weights/{f}: size");
        let digest: String = Sha256::digest(&bytes)
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        assert_eq!(&digest, sha, "weights/{f}: SHA-256");
    }
}

#[test]
fn manifest_parser_reads_entries() {
    let e = entries("# c\n\nfile:  a/b.bin\nsha256:  ab12\nsize:  7 bytes\ncontents: x\n");
    assert_eq!(e["a/b.bin"], ("ab12".to_string(), 7));
}
