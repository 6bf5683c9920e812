//! Padding into the unified 128-dimensional state and action vectors of UniT: padding comes
//! after normalisation, so padded dimensions are exactly 0 in model space.

use crate::DataError;

pub const UNIFIED_DIM: usize = 128;

/// Pads (or, like the official loader, truncates) an encoded state to [`UNIFIED_DIM`], with the
/// mask true on real dimensions.
pub fn pad_state(encoded: &[f32]) -> (Vec<f32>, Vec<bool>) {
    let n = encoded.len().min(UNIFIED_DIM);
    let mut v = vec![0.0; UNIFIED_DIM];
    v[..n].copy_from_slice(&encoded[..n]);
    let mask = (0..UNIFIED_DIM).map(|i| i < n).collect();
    (v, mask)
}

/// Pads `rows` encoded actions of `width` each to `[rows, UNIFIED_DIM]`; wider actions are an
/// error (they cannot be represented).
pub fn pad_actions(encoded: &[f32], width: usize) -> Result<(Vec<f32>, Vec<bool>), DataError> {
    if width > UNIFIED_DIM {
        return Err(DataError::invalid(format!(
            "action has {width} encoded dims, at most {UNIFIED_DIM} fit the unified vector"
        )));
    }
    if width == 0 || !encoded.len().is_multiple_of(width) {
        return Err(DataError::invalid(format!(
            "{} action values are not whole rows of {width}",
            encoded.len()
        )));
    }
    let rows = encoded.len() / width;
    let mut v = vec![0.0; rows * UNIFIED_DIM];
    let mut mask = vec![false; rows * UNIFIED_DIM];
    for (r, row) in encoded.chunks_exact(width).enumerate() {
        v[r * UNIFIED_DIM..r * UNIFIED_DIM + width].copy_from_slice(row);
        mask[r * UNIFIED_DIM..r * UNIFIED_DIM + width].fill(true);
    }
    Ok((v, mask))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn padding_is_zero_and_masked() {
        let (v, m) = pad_actions(&[1.0, 2.0, 3.0, 4.0], 2).unwrap();
        assert_eq!(v.len(), 2 * UNIFIED_DIM);
        assert_eq!(&v[..3], &[1.0, 2.0, 0.0]);
        assert_eq!(&v[UNIFIED_DIM..UNIFIED_DIM + 3], &[3.0, 4.0, 0.0]);
        assert_eq!(m.iter().filter(|&&b| b).count(), 4);
        assert!(
            pad_actions(&[0.0; 129], 129)
                .unwrap_err()
                .to_string()
                .contains("at most 128")
        );
        let (s, sm) = pad_state(&[0.5; 200]);
        assert_eq!((s.len(), sm.iter().all(|&b| b)), (UNIFIED_DIM, true));
    }
}
