//! Byte-reproducible safetensors files. burn writes the header's `__metadata__` from a hash map,
//! so two saves of the same weights can order it differently and differ in their bytes (and in
//! the SHA-256 a MANIFEST records). Rewriting the header with every object's keys sorted makes
//! the file a function of its tensors and metadata alone; the tensor data is not touched.

use std::path::Path;

use serde_json::{Map, Value};

/// Rewrites `path`'s header in canonical form: every JSON object's keys sorted, padded with
/// spaces to a multiple of 8 bytes as the format's writers do. A file already canonical is
/// left as it is.
pub fn canonicalise(path: &Path) -> std::io::Result<()> {
    let bytes = std::fs::read(path)?;
    let bad = |what: String| {
        std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("{}: {what}", path.display()),
        )
    };
    let len = bytes
        .get(..8)
        .map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")) as usize)
        .ok_or_else(|| bad("shorter than a safetensors header's length".into()))?;
    let header = bytes
        .get(8..8 + len)
        .ok_or_else(|| bad(format!("a header of {len} bytes runs past the file's end")))?;
    let value: Value =
        serde_json::from_slice(header).map_err(|e| bad(format!("the header is not JSON: {e}")))?;
    let mut canonical = serde_json::to_vec(&sorted(value)).map_err(|e| bad(e.to_string()))?;
    canonical.resize(canonical.len().next_multiple_of(8), b' ');
    if canonical == header {
        return Ok(());
    }
    let mut out = Vec::with_capacity(8 + canonical.len() + bytes.len() - 8 - len);
    out.extend_from_slice(&(canonical.len() as u64).to_le_bytes());
    out.extend_from_slice(&canonical);
    out.extend_from_slice(&bytes[8 + len..]);
    std::fs::write(path, out)
}

/// `value` with every object's keys in sorted order (whichever map serde_json was built with).
fn sorted(value: Value) -> Value {
    match value {
        Value::Object(map) => {
            let mut entries: Vec<(String, Value)> = map.into_iter().collect();
            entries.sort_by(|a, b| a.0.cmp(&b.0));
            Value::Object(
                entries
                    .into_iter()
                    .map(|(k, v)| (k, sorted(v)))
                    .collect::<Map<_, _>>(),
            )
        }
        Value::Array(items) => Value::Array(items.into_iter().map(sorted).collect()),
        other => other,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A safetensors file of one f32 tensor `[1.5, -2]` whose header is `header`.
    fn file(header: &str) -> Vec<u8> {
        let mut out = (header.len() as u64).to_le_bytes().to_vec();
        out.extend_from_slice(header.as_bytes());
        for x in [1.5f32, -2.0] {
            out.extend_from_slice(&x.to_le_bytes());
        }
        out
    }

    /// Two files differing only in their metadata's order become the same bytes, still read
    /// as the same tensor and metadata; a canonical file is left untouched.
    #[test]
    fn metadata_order_no_longer_changes_the_bytes() {
        let dir = std::env::temp_dir().join(format!("wmunit-canon-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let t = r#""w":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}"#;
        let a = dir.join("a.safetensors");
        let b = dir.join("b.safetensors");
        std::fs::write(
            &a,
            file(&format!(
                r#"{{"__metadata__":{{"version":"1","format":"st"}},{t}}}"#
            )),
        )
        .unwrap();
        std::fs::write(
            &b,
            file(&format!(
                r#"{{{t},"__metadata__":{{"format":"st","version":"1"}}}}"#
            )),
        )
        .unwrap();
        assert_ne!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
        canonicalise(&a).unwrap();
        canonicalise(&b).unwrap();
        let bytes = std::fs::read(&a).unwrap();
        assert_eq!(bytes, std::fs::read(&b).unwrap());
        assert_eq!(bytes[8..].len() % 8, 0, "the header is padded to 8 bytes");
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        let m = meta.metadata().as_ref().unwrap();
        assert_eq!((m["format"].as_str(), m["version"].as_str()), ("st", "1"));
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let w = st.tensor("w").unwrap();
        assert_eq!(w.data(), file("")[8..].to_vec().as_slice());
        let modified = std::fs::metadata(&a).unwrap().modified().unwrap();
        canonicalise(&a).unwrap();
        assert_eq!(std::fs::metadata(&a).unwrap().modified().unwrap(), modified);
        assert!(canonicalise(&dir.join("missing")).is_err());
        std::fs::write(&a, [1u8, 2]).unwrap();
        let err = canonicalise(&a).unwrap_err().to_string();
        assert!(
            err.contains("a.safetensors") && err.contains("header"),
            "{err}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
