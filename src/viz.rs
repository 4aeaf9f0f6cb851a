//! Pictures for people: PNG encoding of frames, a depth colour map, a segmentation palette.

use crate::sim::Frame;
use std::path::Path;

#[derive(Debug, thiserror::Error)]
pub enum VizError {
    #[error("cannot encode {path}: {source}")]
    Encode {
        path: String,
        #[source]
        source: image::ImageError,
    },
    #[error("cannot write {path}: {source}")]
    Write {
        path: String,
        #[source]
        source: std::io::Error,
    },
}

/// Encode an RGB buffer as PNG and write it atomically.
pub fn write_png(path: &Path, width: usize, height: usize, rgb: &[u8]) -> Result<(), VizError> {
    let mut bytes = Vec::new();
    let enc = image::codecs::png::PngEncoder::new(&mut bytes);
    image::ImageEncoder::write_image(enc, rgb, width as u32, height as u32, image::ExtendedColorType::Rgb8)
        .map_err(|source| VizError::Encode { path: path.display().to_string(), source })?;
    crate::util::write_atomic(path, &bytes)
        .map_err(|source| VizError::Write { path: path.display().to_string(), source })
}

/// Turbo-like colour map of t in [0, 1] (near = dark blue, far = dark red).
pub fn colormap(t: f32) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0);
    // Polynomial fit of Google's Turbo map (Mikhailov 2019)
    let r =
        0.13572138 + t * (4.6153926 + t * (-42.66032258 + t * (132.13108234 + t * (-152.94239396 + t * 59.28637943))));
    let g = 0.09140261 + t * (2.19418839 + t * (4.84296658 + t * (-14.18503333 + t * (4.27729857 + t * 2.82956604))));
    let b =
        0.1066733 + t * (12.64194608 + t * (-60.58204836 + t * (110.36276771 + t * (-89.90310912 + t * 27.34824973))));
    [(r.clamp(0.0, 1.0) * 255.0) as u8, (g.clamp(0.0, 1.0) * 255.0) as u8, (b.clamp(0.0, 1.0) * 255.0) as u8]
}

/// Depth as colour, scaled between the nearest and farthest surface; no surface is black.
pub fn depth_to_rgb(frame: &Frame) -> Vec<u8> {
    let valid = frame.depth.iter().copied().filter(|d| *d > 0.0);
    let (lo, hi) = valid.fold((f32::MAX, 0.0f32), |(lo, hi), d| (lo.min(d), hi.max(d)));
    let span = (hi - lo).max(1e-6);
    frame.depth.iter().flat_map(|&d| if d > 0.0 { colormap((d - lo) / span) } else { [0, 0, 0] }).collect()
}

/// A distinct colour per segmentation id (0 = black).
pub fn seg_color(id: u16) -> [u8; 3] {
    if id == 0 {
        return [0, 0, 0];
    }
    let h = (id as f32 * 0.618_034).fract();
    let s = 0.65 + 0.35 * ((id as f32 * 0.377).fract());
    hsv_to_rgb(h, s, 0.95)
}

fn hsv_to_rgb(h: f32, s: f32, v: f32) -> [u8; 3] {
    let i = (h * 6.0).floor();
    let f = h * 6.0 - i;
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - f * s), v * (1.0 - (1.0 - f) * s));
    let (r, g, b) = match i as i32 % 6 {
        0 => (v, t, p),
        1 => (q, v, p),
        2 => (p, v, t),
        3 => (p, q, v),
        4 => (t, p, v),
        _ => (v, p, q),
    };
    [(r * 255.0) as u8, (g * 255.0) as u8, (b * 255.0) as u8]
}

pub fn seg_to_rgb(frame: &Frame) -> Vec<u8> {
    frame.seg.iter().flat_map(|&s| seg_color(s)).collect()
}
