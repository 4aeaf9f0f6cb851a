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

/// Write RGB frames as an animated GIF (`delay_ms` per frame, looping), atomically.
pub fn write_gif(path: &Path, width: usize, height: usize, frames: &[Vec<u8>], delay_ms: u32) -> Result<(), VizError> {
    write_gif_delays(path, width, height, frames, &vec![delay_ms; frames.len()])
}

/// A looping GIF whose frame `i` shows for `delays_ms[i]`.
pub fn write_gif_delays(
    path: &Path,
    width: usize,
    height: usize,
    frames: &[Vec<u8>],
    delays_ms: &[u32],
) -> Result<(), VizError> {
    let err = |source| VizError::Encode { path: path.display().to_string(), source };
    let mut bytes = Vec::new();
    {
        let mut enc = image::codecs::gif::GifEncoder::new_with_speed(&mut bytes, 10);
        enc.set_repeat(image::codecs::gif::Repeat::Infinite).map_err(err)?;
        for (f, &delay_ms) in frames.iter().zip(delays_ms) {
            let rgba: Vec<u8> = f.chunks_exact(3).flat_map(|p| [p[0], p[1], p[2], 255]).collect();
            let buf = image::RgbaImage::from_raw(width as u32, height as u32, rgba).ok_or_else(|| {
                err(image::ImageError::Parameter(image::error::ParameterError::from_kind(
                    image::error::ParameterErrorKind::DimensionMismatch,
                )))
            })?;
            let frame = image::Frame::from_parts(buf, 0, 0, image::Delay::from_numer_denom_ms(delay_ms, 1));
            enc.encode_frame(frame).map_err(err)?;
        }
    }
    crate::util::write_atomic(path, &bytes)
        .map_err(|source| VizError::Write { path: path.display().to_string(), source })
}

/// Turbo-like colour map of t in [0, 1] (near = dark blue, far = dark red).
pub fn colormap(t: f32) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0);
    // Polynomial fit of Google's Turbo map (Mikhailov 2019)
    let r = 0.13572138 + t * (4.6153926 + t * (-42.660_324 + t * (132.131_09 + t * (-152.942_4 + t * 59.286_38))));
    let g = 0.09140261 + t * (2.194_188_4 + t * (4.842_966_6 + t * (-14.185_034 + t * (4.277_298_5 + t * 2.829_566))));
    let b = 0.1066733 + t * (12.641_946 + t * (-60.582_047 + t * (110.362_77 + t * (-89.903_11 + t * 27.348_25))));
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

/// An isometric picture of a voxel grid (`[10, X, Y, Z]`, PerAct's channels): every occupied
/// voxel drawn as a square in its mean colour, far to near, seen from the front camera's side
/// (+x, -y, above); the `target` voxel, if any, in magenta on top.
pub fn voxel_picture(grid: &[f32], n: usize, target: Option<[usize; 3]>, size: usize) -> Vec<u8> {
    let nn = n * n * n;
    let mut img = vec![245u8; size * size * 3];
    // view direction and screen axes
    let d = [-1.0f32, 1.0, -1.0].map(|v| v / 3f32.sqrt());
    let r = [1.0f32 / 2f32.sqrt(), 1.0 / 2f32.sqrt(), 0.0];
    // up = r x d
    let up = [r[1] * d[2] - r[2] * d[1], r[2] * d[0] - r[0] * d[2], r[0] * d[1] - r[1] * d[0]];
    let dot = |a: [f32; 3], b: [f32; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    // the grid's corners fix the scale so that the whole cube fits
    let (mut umin, mut umax, mut vmin, mut vmax) = (f32::MAX, f32::MIN, f32::MAX, f32::MIN);
    for c in 0..8 {
        let p = [(c & 1) as f32, ((c >> 1) & 1) as f32, ((c >> 2) & 1) as f32].map(|v| v * n as f32);
        let (u, v) = (dot(p, r), dot(p, up));
        umin = umin.min(u);
        umax = umax.max(u);
        vmin = vmin.min(v);
        vmax = vmax.max(v);
    }
    let scale = 0.92 * size as f32 / (umax - umin).max(vmax - vmin);
    let (ou, ov) = ((umin + umax) / 2.0, (vmin + vmax) / 2.0);
    let to_px = |p: [f32; 3]| {
        let x = (dot(p, r) - ou) * scale + size as f32 / 2.0;
        let y = size as f32 / 2.0 - (dot(p, up) - ov) * scale;
        (x, y)
    };
    let square = |img: &mut Vec<u8>, cx: f32, cy: f32, half: f32, color: [u8; 3], border: [u8; 3]| {
        let (x0, x1) = ((cx - half).floor().max(0.0) as usize, ((cx + half).ceil() as usize).min(size));
        let (y0, y1) = ((cy - half).floor().max(0.0) as usize, ((cy + half).ceil() as usize).min(size));
        for y in y0..y1 {
            for x in x0..x1 {
                let edge = (x as f32 - (cx - half)).abs() < 1.0
                    || (x as f32 - (cx + half - 1.0)).abs() < 1.0
                    || (y as f32 - (cy - half)).abs() < 1.0
                    || (y as f32 - (cy + half - 1.0)).abs() < 1.0;
                let c = if edge { border } else { color };
                img[3 * (y * size + x)..3 * (y * size + x) + 3].copy_from_slice(&c);
            }
        }
    };
    // the grid's floor outline for orientation
    for i in 0..=n {
        for (a, b) in
            [([i as f32, 0.0, 0.0], [i as f32, n as f32, 0.0]), ([0.0, i as f32, 0.0], [n as f32, i as f32, 0.0])]
        {
            for s in 0..200 {
                let t = s as f32 / 199.0;
                let (x, y) = to_px([a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, 0.0]);
                if x >= 0.0 && y >= 0.0 && (x as usize) < size && (y as usize) < size {
                    let k = 3 * (y as usize * size + x as usize);
                    img[k..k + 3].copy_from_slice(&[215, 215, 220]);
                }
            }
        }
    }
    let mut voxels: Vec<(f32, usize)> = (0..nn)
        .filter(|&v| grid.get(9 * nn + v).copied().unwrap_or(0.0) > 0.0)
        .map(|v| {
            let (i, j, k) = (v / (n * n), (v / n) % n, v % n);
            (i as f32 - j as f32 + k as f32, v)
        })
        .collect();
    voxels.sort_by(|a, b| a.0.total_cmp(&b.0));
    let half = 0.62 * scale;
    for &(_, v) in &voxels {
        let (i, j, k) = (v / (n * n), (v / n) % n, v % n);
        let (x, y) = to_px([i as f32 + 0.5, j as f32 + 0.5, k as f32 + 0.5]);
        let c = [3, 4, 5].map(|ch| ((grid[ch * nn + v] + 1.0) * 127.5).clamp(0.0, 255.0) as u8);
        let b = c.map(|x| (x as f32 * 0.6) as u8);
        square(&mut img, x, y, half, c, b);
    }
    if let Some([i, j, k]) = target {
        let (x, y) = to_px([i as f32 + 0.5, j as f32 + 0.5, k as f32 + 0.5]);
        square(&mut img, x, y, half * 1.8, [255, 0, 200], [90, 0, 70]);
    }
    img
}
