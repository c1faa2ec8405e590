//! Pictures of evaluated episodes: the overview camera's last frame, with the probe-tip path
//! drawn over the target region (the paper's Fig. 3), and the wrist frames as an animated GIF.

use image::codecs::gif::{GifEncoder, Repeat};
use image::{Delay, Frame, RgbaImage};
use std::path::{Path, PathBuf};
use tissue_scan_core::image_io::RgbImage;

/// Milliseconds a wrist frame is shown (the paper's simulated 5 mm steps, played at 10 per second).
const FRAME_MS: u32 = 100;

/// Where episode `index`'s overview and GIF go in `dir`.
pub fn paths(dir: &Path, index: usize) -> (PathBuf, PathBuf) {
    (dir.join(format!("episode_{index:03}_overview.png")), dir.join(format!("episode_{index:03}_wrist.gif")))
}

/// Writes episode `index`'s overview (when the server sent one) and its wrist GIF into `dir`.
pub fn save_episode(dir: &Path, index: usize, overview: Option<&RgbImage>, frames: &[RgbImage]) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    let (overview_path, gif_path) = paths(dir, index);
    if let Some(image) = overview {
        image.write_png(&overview_path)?;
    }
    let file = std::io::BufWriter::new(std::fs::File::create(&gif_path)?);
    write_gif(file, frames).map_err(std::io::Error::other)
}

/// Encodes `frames` as a looping GIF.
pub fn write_gif<W: std::io::Write>(out: W, frames: &[RgbImage]) -> image::ImageResult<()> {
    // Speed 20 of 1-30: colour quantisation good enough for 240 px frames, ~10 ms a frame.
    let mut encoder = GifEncoder::new_with_speed(out, 20);
    encoder.set_repeat(Repeat::Infinite)?;
    for f in frames {
        let rgba: Vec<u8> = f.data.chunks_exact(3).flat_map(|p| [p[0], p[1], p[2], 255]).collect();
        let image = RgbaImage::from_raw(f.width, f.height, rgba).expect("frame size matches its data");
        encoder.encode_frame(Frame::from_parts(image, 0, 0, Delay::from_numer_denom_ms(FRAME_MS, 1)))?;
    }
    Ok(())
}

/// Copies the files of `from` (if it exists) into `to` (the pictures of a merged job's parts).
pub fn copy_all(from: &Path, to: &Path) -> std::io::Result<()> {
    if !from.is_dir() {
        return Ok(());
    }
    std::fs::create_dir_all(to)?;
    for entry in std::fs::read_dir(from)? {
        let entry = entry?;
        std::fs::copy(entry.path(), to.join(entry.file_name()))?;
    }
    Ok(())
}
