//! A whole video through the autoencoder and back, grouped as rollouts group it: the first
//! frame coded alone (a conditioning frame), then one latent per group of `T` frames. Groups go
//! through in batches so memory stays flat for long videos.

use burn::tensor::Device;
use wmunit_video::Frame;

use super::autoencoder::Autoencoder;
use super::error::WmError;
use super::frames::{frames_to_tensor, tensor_to_frames};

/// Groups coded per batch.
const GROUPS_PER_BATCH: usize = 8;

/// Checks that `frames` (all of one size, `1 + k·T` of them) can be coded by `ae`; the error
/// names what was expected.
pub fn check_video(ae: &Autoencoder, frames: &[Frame]) -> Result<(), WmError> {
    let Some(first) = frames.first() else {
        return Err(WmError::invalid("frames", "at least one frame"));
    };
    let (w, h) = first.dimensions();
    ae.check_frame_size(w as usize, h as usize, 3)
        .map_err(|e| WmError::invalid("frames", e))?;
    if let Some(i) = frames.iter().position(|f| f.dimensions() != (w, h)) {
        let (fw, fh) = frames[i].dimensions();
        return Err(WmError::invalid(
            format!("frames[{i}]"),
            format!("{w}x{h} like frame 0, got {fw}x{fh}"),
        ));
    }
    ae.check_frame_count(frames.len())
        .map_err(|e| WmError::invalid("frames", e))
}

/// `frames` encoded and decoded: frame 0 from its lone latent (the first of the `T` frames it
/// decodes to), then each group of `T` from its latent.
pub fn reconstruct(
    ae: &Autoencoder,
    frames: &[Frame],
    device: &Device,
) -> Result<Vec<Frame>, WmError> {
    check_video(ae, frames)?;
    let t = ae.temporal_factor();
    let lone = ae.decode_frames(ae.encode_frames(frames_to_tensor(&[&frames[0]], device)));
    let mut out = tensor_to_frames(lone)?;
    out.truncate(1);
    for batch in frames[1..].chunks(GROUPS_PER_BATCH * t) {
        let refs: Vec<&Frame> = batch.iter().collect();
        let z = ae.encode_groups(frames_to_tensor(&refs, device));
        out.extend(tensor_to_frames(ae.decode_frames(z))?);
    }
    Ok(out)
}

/// The longest prefix of a `len`-frame video that `ae` can code (`1 + k·T` frames).
pub fn codable_len(ae: &Autoencoder, len: usize) -> usize {
    let t = ae.temporal_factor();
    if len == 0 { 0 } else { 1 + (len - 1) / t * t }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wm::AutoencoderConfig;

    fn frames(n: usize, w: u32, h: u32) -> Vec<Frame> {
        (0..n)
            .map(|i| {
                Frame::from_fn(w, h, |x, y| {
                    image::Rgb([(x * 7) as u8, (y * 5) as u8, (i * 30) as u8])
                })
            })
            .collect()
    }

    #[test]
    fn reconstructs_grouped_videos_and_names_bad_input() {
        let device = Device::flex();
        let ae = AutoencoderConfig {
            channels: vec![],
            width: Some(8),
            patch: 4,
            mid_blocks: 2,
            latent_channels: 4,
            temporal_factor: 4,
            ..AutoencoderConfig::default()
        }
        .init(&device);
        let video = frames(9, 16, 8);
        let out = reconstruct(&ae, &video, &device).expect("1 + 2·4 frames");
        assert_eq!(out.len(), 9);
        assert_eq!(out[0].dimensions(), (16, 8));
        // The same frames through the model's own calls.
        let z = ae.encode_groups(frames_to_tensor(
            &video[1..].iter().collect::<Vec<_>>(),
            &device,
        ));
        let groups = tensor_to_frames(ae.decode_frames(z)).expect("frames");
        assert_eq!(&out[1..], &groups[..]);
        assert_eq!(codable_len(&ae, 11), 9);
        let e = reconstruct(&ae, &video[..7], &device)
            .unwrap_err()
            .to_string();
        assert!(e.contains("7 frames") && e.contains("groups of 4"), "{e}");
        let e = reconstruct(&ae, &frames(5, 18, 8), &device)
            .unwrap_err()
            .to_string();
        assert!(e.contains("18x8") && e.contains("spatial factor 4"), "{e}");
        let mut mixed = frames(5, 16, 8);
        mixed[3] = frames(1, 32, 8).remove(0);
        let e = reconstruct(&ae, &mixed, &device).unwrap_err().to_string();
        assert!(e.contains("frames[3]"), "{e}");
    }
}
