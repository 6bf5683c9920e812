//! A decoded 8-bit 4:2:0 picture, owned, and its conversion to RGB.

/// Whether luma spans 16–235 (limited, "MPEG", the default of LeRobot's SVT-AV1 videos) or
/// 0–255.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ColorRange {
    Limited,
    Full,
}

/// The YUV→RGB matrix: BT.709 when the stream says so, otherwise BT.601 (what ffmpeg assumes
/// for an unspecified matrix, as LeRobot's videos have).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Matrix {
    Bt601,
    Bt709,
}

/// One picture: Y (`width × height`), then U and V (`⌈w/2⌉ × ⌈h/2⌉` each), tightly packed.
#[derive(Debug, Clone, PartialEq)]
pub struct Picture {
    pub width: usize,
    pub height: usize,
    pub y: Vec<u8>,
    pub u: Vec<u8>,
    pub v: Vec<u8>,
    pub range: ColorRange,
    pub matrix: Matrix,
}

impl Picture {
    /// The planes as one buffer, Y then U then V (the layout of a yuv420p frame).
    pub fn yuv420(&self) -> Vec<u8> {
        [&self.y[..], &self.u, &self.v].concat()
    }

    /// Interleaved RGB8, `width × height × 3`, each chroma sample applied to its 2×2 luma block
    /// (as ffmpeg's unscaled yuv420p→rgb24 path does), rounded to nearest.
    pub fn to_rgb(&self) -> Vec<u8> {
        let (kr, kb) = match self.matrix {
            Matrix::Bt601 => (0.299, 0.114),
            Matrix::Bt709 => (0.2126, 0.0722),
        };
        let kg = 1.0 - kr - kb;
        let (y_off, y_scale, c_scale) = match self.range {
            ColorRange::Limited => (16.0, 255.0 / 219.0, 255.0 / 224.0),
            ColorRange::Full => (0.0, 1.0, 1.0),
        };
        let cw = self.width.div_ceil(2);
        let mut rgb = vec![0u8; self.width * self.height * 3];
        let clamp = |v: f32| v.round().clamp(0.0, 255.0) as u8;
        for row in 0..self.height {
            for col in 0..self.width {
                let c = (row / 2) * cw + col / 2;
                let y = (f32::from(self.y[row * self.width + col]) - y_off) * y_scale;
                let u = (f32::from(self.u[c]) - 128.0) * c_scale;
                let v = (f32::from(self.v[c]) - 128.0) * c_scale;
                let r = y + 2.0 * (1.0 - kr) * v;
                let b = y + 2.0 * (1.0 - kb) * u;
                let g = y - (2.0 * kb * (1.0 - kb) * u + 2.0 * kr * (1.0 - kr) * v) / kg;
                let at = (row * self.width + col) * 3;
                rgb[at] = clamp(r);
                rgb[at + 1] = clamp(g);
                rgb[at + 2] = clamp(b);
            }
        }
        rgb
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn limited_range_greys_and_primaries() {
        let pic = |y: u8, u: u8, v: u8| Picture {
            width: 2,
            height: 2,
            y: vec![y; 4],
            u: vec![u],
            v: vec![v],
            range: ColorRange::Limited,
            matrix: Matrix::Bt601,
        };
        assert_eq!(&pic(16, 128, 128).to_rgb()[..3], &[0, 0, 0]);
        assert_eq!(&pic(235, 128, 128).to_rgb()[..3], &[255, 255, 255]);
        // BT.601 limited-range red is (81.48, 90.26, 240) before rounding to levels.
        let red = pic(81, 90, 240).to_rgb();
        assert!(
            red[0] >= 254 && red[1] <= 1 && red[2] <= 1,
            "{:?}",
            &red[..3]
        );
    }
}
