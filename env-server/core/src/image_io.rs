//! Images as the core hands them out ([`RgbImage`]) and their PNG codec: 8-bit RGB, and 16-bit
//! greyscale for depth in millimetres ([`depth_to_mm`]). A leaf module: it imports nothing else
//! from the crate.

use std::path::Path;

/// An 8-bit RGB image, row-major, top row first.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct RgbImage {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `width * height * 3` bytes.
    pub data: Vec<u8>,
}

impl RgbImage {
    /// PNG bytes of the image.
    pub fn encode_png(&self) -> Vec<u8> {
        encode_rgb_png(self.width, self.height, &self.data)
    }

    /// Writes the image as a PNG file.
    pub fn write_png(&self, path: &Path) -> std::io::Result<()> {
        std::fs::write(path, self.encode_png())
    }

    /// Reads an 8-bit RGB PNG file.
    pub fn read_png(path: &Path) -> Result<Self, String> {
        let bytes = std::fs::read(path).map_err(|e| e.to_string())?;
        let png = decode_png(&bytes)?;
        if png.color != png::ColorType::Rgb || png.bit_depth != png::BitDepth::Eight {
            return Err(format!("expected 8-bit RGB, found {:?} {:?}", png.color, png.bit_depth));
        }
        Ok(RgbImage { width: png.width, height: png.height, data: png.data })
    }
}

/// Depth in metres (0 = invalid) as whole millimetres, the unit of depth PNGs.
pub fn depth_to_mm(depth_m: &[f32]) -> Vec<u16> {
    depth_m.iter().map(|d| (d * 1000.0).round() as u16).collect()
}

/// Encodes an 8-bit RGB or 16-bit greyscale image as PNG bytes.
fn encode_png(width: u32, height: u32, color: png::ColorType, depth: png::BitDepth, data: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    {
        let mut encoder = png::Encoder::new(&mut out, width, height);
        encoder.set_color(color);
        encoder.set_depth(depth);
        // Fast: recording a dataset encodes two images per step.
        encoder.set_compression(png::Compression::Fast);
        let mut writer = encoder.write_header().expect("in-memory PNG header");
        writer.write_image_data(data).expect("image data matches its size");
    }
    out
}

/// PNG bytes of an RGB8 image.
pub fn encode_rgb_png(width: u32, height: u32, rgb: &[u8]) -> Vec<u8> {
    encode_png(width, height, png::ColorType::Rgb, png::BitDepth::Eight, rgb)
}

/// PNG bytes of a 16-bit greyscale image (e.g. depth in millimetres).
pub fn encode_gray16_png(width: u32, height: u32, values: &[u16]) -> Vec<u8> {
    let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_be_bytes()).collect();
    encode_png(width, height, png::ColorType::Grayscale, png::BitDepth::Sixteen, &bytes)
}

/// Writes a 16-bit greyscale image (e.g. depth in millimetres).
pub fn write_gray16_png(path: &Path, width: u32, height: u32, values: &[u16]) -> std::io::Result<()> {
    std::fs::write(path, encode_gray16_png(width, height, values))
}

/// A decoded PNG, samples unconverted.
#[derive(Clone, Debug)]
pub struct DecodedPng {
    /// Raw samples, 16-bit ones big-endian.
    pub data: Vec<u8>,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Colour type.
    pub color: png::ColorType,
    /// Bits per sample.
    pub bit_depth: png::BitDepth,
}

/// Decodes PNG bytes without any conversion.
pub fn decode_png(bytes: &[u8]) -> Result<DecodedPng, String> {
    let mut reader = png::Decoder::new(std::io::Cursor::new(bytes)).read_info().map_err(|e| e.to_string())?;
    let mut buf = vec![0; reader.output_buffer_size().ok_or("image too large")?];
    let info = reader.next_frame(&mut buf).map_err(|e| e.to_string())?;
    buf.truncate(info.buffer_size());
    Ok(DecodedPng {
        data: buf,
        width: info.width,
        height: info.height,
        color: info.color_type,
        bit_depth: info.bit_depth,
    })
}
