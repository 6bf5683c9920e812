//! MP4 with H.264 video through OpenH264. Other codecs in MP4 go to `ffmpeg` when present.

use crate::{Frame, Video, VideoError, ffmpeg};
use openh264::OpenH264API;
use openh264::decoder::Decoder;
use openh264::encoder::{
    BitRate, Encoder, EncoderConfig, FrameRate, FrameType, QpRange, RateControlMode,
};
use openh264::formats::{RgbSliceU8, YUVBuffer, YUVSource};
use std::io::BufReader;
use std::path::Path;

const START_CODE: [u8; 4] = [0, 0, 0, 1];

/// What the H.264 reader found in an MP4 file.
enum H264Track {
    Avc {
        track_id: u32,
        fps: f64,
        length_size: usize,
        parameter_sets: Vec<u8>,
        sample_count: u32,
    },
    /// Not H.264: the message names the codec for the ffmpeg fallback.
    Other(String),
}

fn open(path: &Path) -> Result<(mp4::Mp4Reader<BufReader<std::fs::File>>, H264Track), VideoError> {
    let file = std::fs::File::open(path).map_err(|e| VideoError::io(path, e))?;
    let size = file.metadata().map_err(|e| VideoError::io(path, e))?.len();
    let reader = mp4::Mp4Reader::read_header(BufReader::new(file), size)
        .map_err(|e| VideoError::invalid(path, format!("not a readable MP4 file: {e}")))?;
    let video_track = reader
        .tracks()
        .values()
        .find(|t| t.track_type().is_ok_and(|k| k == mp4::TrackType::Video));
    let Some(track) = video_track else {
        // Sample entries the mp4 crate does not know (e.g. av01) leave the track untyped.
        return Ok((
            reader,
            H264Track::Other("an MP4 whose video codec is not H.264".into()),
        ));
    };
    let Some(avc1) = track.trak.mdia.minf.stbl.stsd.avc1.as_ref() else {
        let codec = track
            .box_type()
            .map(|b| b.to_string())
            .unwrap_or_else(|_| "unknown".into());
        return Ok((
            reader,
            H264Track::Other(format!("MP4 video with codec `{codec}`")),
        ));
    };
    let fps = match track.frame_rate() {
        f if f.is_finite() && f > 0.0 => f,
        _ => Video::DEFAULT_FPS,
    };
    let mut parameter_sets = Vec::new();
    for nal in avc1
        .avcc
        .sequence_parameter_sets
        .iter()
        .chain(&avc1.avcc.picture_parameter_sets)
    {
        parameter_sets.extend_from_slice(&START_CODE);
        parameter_sets.extend_from_slice(&nal.bytes);
    }
    let info = H264Track::Avc {
        track_id: track.track_id(),
        fps,
        length_size: usize::from(avc1.avcc.length_size_minus_one & 3) + 1,
        parameter_sets,
        sample_count: track.sample_count(),
    };
    Ok((reader, info))
}

/// Decodes up to `max_frames` pictures of an H.264 MP4, handing each decoded picture to `sink`.
/// Returns the frame rate.
fn decode(
    path: &Path,
    max_frames: usize,
    sink: &mut dyn FnMut(&openh264::decoder::DecodedYUV<'_>),
) -> Result<Option<f64>, VideoError> {
    let (mut reader, info) = open(path)?;
    let H264Track::Avc {
        track_id,
        fps,
        length_size,
        parameter_sets,
        sample_count,
    } = info
    else {
        return Ok(None);
    };
    // No flush after each packet: with B-frames (High profile, e.g. libx264 defaults) an early
    // flush breaks the decoder's reordering; the remaining pictures are flushed at the end.
    let config = openh264::decoder::DecoderConfig::new()
        .flush_after_decode(openh264::decoder::Flush::NoFlush);
    let mut decoder = Decoder::with_api_config(OpenH264API::from_source(), config)
        .map_err(|e| VideoError::invalid(path, format!("OpenH264 decoder: {e}")))?;
    let mut produced = 0;
    let mut packet = Vec::new();
    for sample_id in 1..=sample_count {
        if produced >= max_frames {
            return Ok(Some(fps));
        }
        let sample = reader
            .read_sample(track_id, sample_id)
            .map_err(|e| {
                VideoError::invalid(path, format!("sample {sample_id}: {e} (truncated file?)"))
            })?
            .ok_or_else(|| {
                VideoError::invalid(
                    path,
                    format!("sample {sample_id} is missing (truncated file?)"),
                )
            })?;
        packet.clear();
        if sample_id == 1 {
            packet.extend_from_slice(&parameter_sets);
        }
        avcc_to_annex_b(&sample.bytes, length_size, &mut packet)
            .map_err(|e| VideoError::invalid(path, format!("sample {sample_id}: {e}")))?;
        let decoded = decoder.decode(&packet).map_err(|e| {
            VideoError::invalid(
                path,
                format!("H.264 decoding failed at sample {sample_id}: {e}"),
            )
        })?;
        if let Some(yuv) = decoded {
            sink(&yuv);
            produced += 1;
        }
    }
    let rest = decoder
        .flush_remaining()
        .map_err(|e| VideoError::invalid(path, format!("H.264 decoding failed at the end: {e}")))?;
    for yuv in rest.iter().take(max_frames.saturating_sub(produced)) {
        sink(yuv);
    }
    Ok(Some(fps))
}

pub(crate) fn read(path: &Path) -> Result<Video, VideoError> {
    let mut frames = Vec::new();
    match decode(path, usize::MAX, &mut |yuv| frames.push(to_rgb(yuv)))? {
        Some(fps) => Video::new(frames, fps).map_err(|e| VideoError::invalid(path, e)),
        None => match open(path)?.1 {
            H264Track::Other(what) => ffmpeg::read(path, &what),
            H264Track::Avc { .. } => Err(VideoError::invalid(
                path,
                "unreachable: H.264 track not decoded",
            )),
        },
    }
}

/// The decoded 4:2:0 planes of one picture, tightly packed: Y (`w·h`), then U and V
/// (`⌈w/2⌉·⌈h/2⌉` each). These are bit-exact decoder output, the target any conforming H.264
/// decoder reproduces.
pub fn read_mp4_yuv420(path: &Path, max_frames: usize) -> Result<Vec<Vec<u8>>, VideoError> {
    let mut out = Vec::new();
    let decoded = decode(path, max_frames, &mut |yuv| {
        let (w, h) = yuv.dimensions();
        let (sy, su, sv) = yuv.strides();
        let (cw, ch) = (w.div_ceil(2), h.div_ceil(2));
        let mut bytes = Vec::with_capacity(w * h + 2 * cw * ch);
        for r in 0..h {
            bytes.extend_from_slice(&yuv.y()[r * sy..r * sy + w]);
        }
        for (plane, stride) in [(yuv.u(), su), (yuv.v(), sv)] {
            for r in 0..ch {
                bytes.extend_from_slice(&plane[r * stride..r * stride + cw]);
            }
        }
        out.push(bytes);
    })?;
    match decoded {
        Some(_) => Ok(out),
        None => Err(VideoError::invalid(path, "not an H.264 MP4")),
    }
}

fn to_rgb(yuv: &openh264::decoder::DecodedYUV<'_>) -> Frame {
    let (w, h) = yuv.dimensions();
    let mut rgb = vec![0u8; w * h * 3];
    yuv.write_rgb8(&mut rgb);
    // The buffer has exactly w*h*3 bytes, so from_raw cannot fail.
    Frame::from_raw(w as u32, h as u32, rgb).unwrap_or_default()
}

/// Rewrites length-prefixed NAL units (MP4's AVCC layout) as start-code-prefixed ones.
fn avcc_to_annex_b(mut data: &[u8], length_size: usize, out: &mut Vec<u8>) -> Result<(), String> {
    while !data.is_empty() {
        if data.len() < length_size {
            return Err("truncated NAL length".into());
        }
        let len = data[..length_size]
            .iter()
            .fold(0usize, |acc, &b| (acc << 8) | usize::from(b));
        data = &data[length_size..];
        if len > data.len() {
            return Err(format!(
                "NAL unit of {len} bytes runs past the sample's {} bytes",
                data.len()
            ));
        }
        out.extend_from_slice(&START_CODE);
        out.extend_from_slice(&data[..len]);
        data = &data[len..];
    }
    Ok(())
}

/// Splits an Annex-B byte stream into NAL units (without start codes).
fn annex_b_units(data: &[u8]) -> Vec<&[u8]> {
    let mut starts = Vec::new();
    let mut i = 0;
    while i + 3 <= data.len() {
        if data[i] == 0 && data[i + 1] == 0 && data[i + 2] == 1 {
            starts.push(i + 3);
            i += 3;
        } else {
            i += 1;
        }
    }
    starts
        .iter()
        .enumerate()
        .map(|(k, &s)| {
            let mut end = starts.get(k + 1).map_or(data.len(), |&n| n - 3);
            while end > s && data[end - 1] == 0 {
                end -= 1; // the zero of a 4-byte start code, or trailing zeros
            }
            &data[s..end]
        })
        .filter(|u| !u.is_empty())
        .collect()
}

/// Encodes H.264 (high quality: QP at most 18) into an MP4. Odd frame sizes are rejected, since
/// 4:2:0 chroma needs even sizes.
pub(crate) fn write(path: &Path, video: &Video) -> Result<(), VideoError> {
    let (w, h) = video.dimensions();
    if w % 2 != 0 || h % 2 != 0 {
        return Err(VideoError::invalid(
            path,
            format!("H.264 needs even frame sizes, got {w}x{h}"),
        ));
    }
    let fps = video.fps;
    let config = EncoderConfig::new()
        .max_frame_rate(FrameRate::from_hz(fps as f32))
        .rate_control_mode(RateControlMode::Quality)
        .bitrate(BitRate::from_bps(
            (f64::from(w * h) * fps * 2.0).clamp(100_000.0, 4e8) as u32,
        ))
        .qp(QpRange::new(0, 18))
        .skip_frames(false);
    let mut encoder = Encoder::with_api_config(OpenH264API::from_source(), config)
        .map_err(|e| VideoError::invalid(path, format!("OpenH264 encoder: {e}")))?;

    let timescale = 90_000u32;
    let duration = (f64::from(timescale) / fps).round() as u32;
    let mut sps = None;
    let mut pps = None;
    let mut samples = Vec::with_capacity(video.len());
    for (i, frame) in video.frames().iter().enumerate() {
        let yuv =
            YUVBuffer::from_rgb8_source(RgbSliceU8::new(frame.as_raw(), (w as usize, h as usize)));
        let stream = encoder.encode(&yuv).map_err(|e| {
            VideoError::invalid(path, format!("H.264 encoding failed at frame {i}: {e}"))
        })?;
        let is_sync = matches!(stream.frame_type(), FrameType::IDR | FrameType::I);
        let bytes = stream.to_vec();
        let mut avcc = Vec::with_capacity(bytes.len());
        for unit in annex_b_units(&bytes) {
            match unit[0] & 0x1f {
                7 => sps = Some(unit.to_vec()),
                8 => pps = Some(unit.to_vec()),
                _ => {
                    avcc.extend_from_slice(&(unit.len() as u32).to_be_bytes());
                    avcc.extend_from_slice(unit);
                }
            }
        }
        if avcc.is_empty() {
            return Err(VideoError::invalid(
                path,
                format!("the encoder produced no picture for frame {i}"),
            ));
        }
        samples.push(mp4::Mp4Sample {
            start_time: i as u64 * u64::from(duration),
            duration,
            rendering_offset: 0,
            is_sync,
            bytes: avcc.into(),
        });
    }
    let (Some(sps), Some(pps)) = (sps, pps) else {
        return Err(VideoError::invalid(path, "the encoder produced no SPS/PPS"));
    };

    let file = std::fs::File::create(path).map_err(|e| VideoError::io(path, e))?;
    let mp4_err = |e: mp4::Error| VideoError::invalid(path, format!("cannot write MP4: {e}"));
    let config = mp4::Mp4Config {
        major_brand: "isom".parse().map_err(mp4_err)?,
        minor_version: 512,
        compatible_brands: ["isom", "iso2", "avc1", "mp41"]
            .iter()
            .map(|b| b.parse())
            .collect::<Result<_, _>>()
            .map_err(mp4_err)?,
        timescale: 1000,
    };
    let mut writer =
        mp4::Mp4Writer::write_start(std::io::BufWriter::new(file), &config).map_err(mp4_err)?;
    writer
        .add_track(&mp4::TrackConfig {
            track_type: mp4::TrackType::Video,
            timescale,
            language: "und".into(),
            media_conf: mp4::MediaConfig::AvcConfig(mp4::AvcConfig {
                width: w as u16,
                height: h as u16,
                seq_param_set: sps,
                pic_param_set: pps,
            }),
        })
        .map_err(mp4_err)?;
    for sample in &samples {
        writer.write_sample(1, sample).map_err(mp4_err)?;
    }
    writer.write_end().map_err(mp4_err)?;
    let mut inner = writer.into_writer();
    std::io::Write::flush(&mut inner).map_err(|e| VideoError::io(path, e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn annex_b_round_trip() {
        let stream = [
            0, 0, 0, 1, 0x67, 1, 2, 0, 0, 1, 0x68, 3, 0, 0, 0, 1, 0x65, 4, 5, 6,
        ];
        let units = annex_b_units(&stream);
        assert_eq!(
            units,
            vec![&[0x67, 1, 2][..], &[0x68, 3][..], &[0x65, 4, 5, 6][..]]
        );
        let mut avcc = Vec::new();
        for u in &units {
            avcc.extend_from_slice(&(u.len() as u32).to_be_bytes());
            avcc.extend_from_slice(u);
        }
        let mut back = Vec::new();
        avcc_to_annex_b(&avcc, 4, &mut back).unwrap();
        assert_eq!(annex_b_units(&back), units);
        assert!(avcc_to_annex_b(&[0, 0, 0, 9, 1], 4, &mut back).is_err());
    }
}
