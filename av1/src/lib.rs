//! AV1 decoding in-process: a safe wrapper around `rav1d`, the Rust port of dav1d.
//!
//! rav1d 1.1 exposes only dav1d's C API (`dav1d_open`, `dav1d_send_data`, `dav1d_get_picture`,
//! …) as `unsafe extern "C"` functions, so this crate holds the project's only `unsafe` code,
//! each block with the contract it meets. It is built without rav1d's assembly (which needs
//! NASM): `cargo build` needs nothing but the Rust toolchain.
//!
//! Input is what an MP4 `av01` track stores per sample: a temporal unit of OBUs in the
//! low-overhead format (ISO/IEC 14496-12 with the AV1 codec binding). Output is 8-bit 4:2:0
//! pictures; other layouts and bit depths are refused with an error.
//!
//! Caution, from rav1d 1.1.0 itself: a malformed frame can make the decoder panic inside an
//! `extern "C"` function, which aborts the process (rav1d issue 1497, fixed upstream but not in
//! a release). Datasets are local files the user chose; do not feed it untrusted network input.

mod decoder;
mod picture;

pub use decoder::Av1Decoder;
pub use picture::{ColorRange, Matrix, Picture};

/// Whether `sample` begins with an AV1 sequence header OBU (with its size field), as the first
/// sample of an MP4 `av01` track does.
pub fn starts_with_sequence_header(sample: &[u8]) -> bool {
    sample
        .first()
        .is_some_and(|&b| b & 0x80 == 0 && (b >> 3) & 0x0f == 1 && b & 0x02 != 0)
}

/// The first sequence header OBU of `sample`, whole (header, size and payload), so decoding can
/// start at a later keyframe whose sample does not repeat it.
pub fn sequence_header_obu(sample: &[u8]) -> Option<&[u8]> {
    let mut at = 0;
    while at < sample.len() {
        let header = sample[at];
        let kind = (header >> 3) & 0x0f;
        let has_extension = header & 0x04 != 0;
        if header & 0x02 == 0 {
            return None; // without size fields the OBUs cannot be walked
        }
        let mut pos = at + 1 + usize::from(has_extension);
        let (size, len) = leb128(sample.get(pos..)?)?;
        pos += len;
        let end = pos.checked_add(size)?;
        if end > sample.len() {
            return None;
        }
        if kind == 1 {
            return Some(&sample[at..end]);
        }
        at = end;
    }
    None
}

/// An unsigned LEB128 value and the bytes it took (at most 8, as AV1 allows).
fn leb128(bytes: &[u8]) -> Option<(usize, usize)> {
    let mut value = 0usize;
    for (i, &b) in bytes.iter().take(8).enumerate() {
        value |= usize::from(b & 0x7f) << (7 * i);
        if b & 0x80 == 0 {
            return Some((value, i + 1));
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn obus_are_walked_by_their_size_fields() {
        // A temporal delimiter (type 2, size 0), then a sequence header (type 1) of 3 bytes.
        let tu = [0x12, 0x00, 0x0a, 0x03, 1, 2, 3, 0x32, 0x01, 9];
        assert_eq!(sequence_header_obu(&tu), Some(&tu[2..7]));
        assert!(!starts_with_sequence_header(&tu));
        assert!(starts_with_sequence_header(&tu[2..]));
        assert_eq!(sequence_header_obu(&[0x32, 0x05, 1]), None); // runs past the end
        assert_eq!(leb128(&[0x80, 0x01]), Some((128, 2)));
    }
}
