//! Decoding speed of the in-process decoders: `cargo run --release -p wmunit-video --example
//! decode_speed -- FILE.mp4 [FILE.mp4 ...]` prints, per file, frames decoded per second to RGB
//! (best of 5 runs). `tools/bench_av1.py` runs it next to PyAV's libdav1d on the same files.

use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    for path in std::env::args().skip(1) {
        let path = std::path::Path::new(&path);
        let mut best = f64::INFINITY;
        let mut frames = 0;
        for _ in 0..5 {
            let t = Instant::now();
            let video = wmunit_video::read_video(path)?;
            best = best.min(t.elapsed().as_secs_f64());
            frames = video.len();
        }
        let (w, h) = wmunit_video::read_video(path)?.dimensions();
        println!(
            "{{\"file\": \"{}\", \"size\": \"{w}x{h}\", \"frames\": {frames}, \"frames_per_s\": {:.1}}}",
            path.display(),
            frames as f64 / best
        );
    }
    Ok(())
}
