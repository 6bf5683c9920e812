//! The rav1d decoder behind a safe push-samples, pull-pictures interface.

use std::ptr::NonNull;

use rav1d::include::dav1d::data::Dav1dData;
use rav1d::include::dav1d::dav1d::{Dav1dContext, Dav1dSettings};
use rav1d::include::dav1d::headers::{DAV1D_MC_BT709, DAV1D_PIXEL_LAYOUT_I420};
use rav1d::include::dav1d::picture::Dav1dPicture;
use rav1d::src::lib::{
    dav1d_close, dav1d_data_create, dav1d_data_unref, dav1d_default_settings, dav1d_get_picture,
    dav1d_open, dav1d_picture_unref, dav1d_send_data,
};

use crate::picture::{ColorRange, Matrix, Picture};

/// dav1d's "try again": the decoder wants its pictures taken before more data, or has none yet.
const EAGAIN: i32 = -11;

/// One AV1 stream's decoder. Single-threaded (`n_threads = 1`, no frame delay), so pictures
/// come out in order, one per shown frame.
pub struct Av1Decoder {
    ctx: Option<Dav1dContext>,
}

impl Av1Decoder {
    pub fn new() -> Result<Av1Decoder, String> {
        let mut settings = std::mem::MaybeUninit::<Dav1dSettings>::uninit();
        // SAFETY: `dav1d_default_settings` writes a whole `Dav1dSettings` to the pointer it is
        // given, which points to writable memory of that type.
        unsafe { dav1d_default_settings(NonNull::from(&mut settings).cast()) };
        // SAFETY: initialised by the call above.
        let mut settings = unsafe { settings.assume_init() };
        settings.n_threads = 1;
        settings.max_frame_delay = 1;
        let mut ctx: Option<Dav1dContext> = None;
        // SAFETY: both pointers are valid for the call; on success `ctx` holds a context that
        // `Drop` closes exactly once.
        let rc = unsafe {
            dav1d_open(
                Some(NonNull::from(&mut ctx)),
                Some(NonNull::from(&mut settings)),
            )
        };
        if rc.0 != 0 || ctx.is_none() {
            return Err(format!("rav1d could not start a decoder (error {})", rc.0));
        }
        Ok(Av1Decoder { ctx })
    }

    /// Feeds one temporal unit (an MP4 sample) and returns the pictures it completes.
    pub fn decode(&mut self, sample: &[u8]) -> Result<Vec<Picture>, String> {
        if sample.is_empty() {
            return Ok(Vec::new());
        }
        // SAFETY: all-zero is dav1d's empty `Dav1dData` (no buffer, no reference).
        let mut data: Dav1dData = unsafe { std::mem::zeroed() };
        // SAFETY: `data` is a valid empty `Dav1dData`; on success the call allocates `sz`
        // writable bytes owned by `data` and returns them.
        let buf = unsafe { dav1d_data_create(Some(NonNull::from(&mut data)), sample.len()) };
        if buf.is_null() {
            return Err(format!("rav1d could not allocate {} bytes", sample.len()));
        }
        // SAFETY: `buf` holds `sample.len()` writable bytes that do not overlap `sample`.
        unsafe { std::ptr::copy_nonoverlapping(sample.as_ptr(), buf, sample.len()) };
        let mut out = Vec::new();
        loop {
            // SAFETY: `ctx` is a live context from `dav1d_open`; `data` is a valid
            // `Dav1dData` that the call consumes in part or in whole.
            let rc = unsafe { dav1d_send_data(self.ctx, Some(NonNull::from(&mut data))) };
            if rc.0 != 0 && rc.0 != EAGAIN {
                // SAFETY: `data` is still ours after a failed send; unref frees it once.
                unsafe { dav1d_data_unref(Some(NonNull::from(&mut data))) };
                return Err(format!("AV1 decoding failed (error {})", rc.0));
            }
            self.drain(&mut out)?;
            if rc.0 == 0 && data.sz == 0 {
                break;
            }
        }
        if data.sz > 0 {
            // SAFETY: as above: what was not consumed is freed once.
            unsafe { dav1d_data_unref(Some(NonNull::from(&mut data))) };
        }
        Ok(out)
    }

    /// The pictures still inside the decoder at the end of the stream.
    pub fn flush(&mut self) -> Result<Vec<Picture>, String> {
        let mut out = Vec::new();
        self.drain(&mut out)?;
        Ok(out)
    }

    fn drain(&mut self, out: &mut Vec<Picture>) -> Result<(), String> {
        loop {
            // SAFETY: all-zero is dav1d's empty `Dav1dPicture`.
            let mut pic: Dav1dPicture = unsafe { std::mem::zeroed() };
            // SAFETY: `ctx` is live; `pic` is an empty picture the call may fill.
            let rc = unsafe { dav1d_get_picture(self.ctx, Some(NonNull::from(&mut pic))) };
            if rc.0 == EAGAIN {
                return Ok(());
            }
            if rc.0 != 0 {
                return Err(format!("AV1 decoding failed (error {})", rc.0));
            }
            let copied = copy_picture(&pic);
            // SAFETY: `pic` was filled by `dav1d_get_picture` and is released exactly once.
            unsafe { dav1d_picture_unref(Some(NonNull::from(&mut pic))) };
            out.push(copied?);
        }
    }
}

/// Copies the planes out of a picture that dav1d filled.
fn copy_picture(pic: &Dav1dPicture) -> Result<Picture, String> {
    let (w, h) = (pic.p.w as usize, pic.p.h as usize);
    if pic.p.bpc != 8 || pic.p.layout != DAV1D_PIXEL_LAYOUT_I420 {
        return Err(format!(
            "AV1 picture of {} bits per component, layout {:?}: only 8-bit 4:2:0 is supported",
            pic.p.bpc, pic.p.layout
        ));
    }
    let (cw, ch) = (w.div_ceil(2), h.div_ceil(2));
    let plane = |i: usize, stride: isize, pw: usize, ph: usize| -> Result<Vec<u8>, String> {
        let base = pic.data[i]
            .ok_or("AV1 picture without planes")?
            .cast::<u8>();
        let mut v = Vec::with_capacity(pw * ph);
        for row in 0..ph {
            // SAFETY: dav1d's plane `i` holds `ph` rows of at least `pw` bytes, `stride` bytes
            // apart (the picture's own geometry); the picture is alive while this runs.
            let line = unsafe {
                std::slice::from_raw_parts(base.as_ptr().offset(row as isize * stride), pw)
            };
            v.extend_from_slice(line);
        }
        Ok(v)
    };
    let (ys, cs) = (pic.stride[0], pic.stride[1]);
    // SAFETY: `seq_hdr` of a returned picture points to the sequence header it was decoded
    // with, alive as long as the picture.
    let header = pic.seq_hdr.map(|s| unsafe { s.as_ref() });
    let range = match header.map(|s| s.color_range) {
        Some(1) => ColorRange::Full,
        _ => ColorRange::Limited,
    };
    let matrix = match header.map(|s| s.mtrx) {
        Some(m) if m == DAV1D_MC_BT709 => Matrix::Bt709,
        _ => Matrix::Bt601,
    };
    Ok(Picture {
        width: w,
        height: h,
        y: plane(0, ys, w, h)?,
        u: plane(1, cs, cw, ch)?,
        v: plane(2, cs, cw, ch)?,
        range,
        matrix,
    })
}

impl Drop for Av1Decoder {
    fn drop(&mut self) {
        // SAFETY: `ctx` came from `dav1d_open` and is closed only here; the call sets it to
        // `None`.
        unsafe { dav1d_close(Some(NonNull::from(&mut self.ctx))) };
    }
}
