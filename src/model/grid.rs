//! The voxel grid as tokens: patchify (and its inverse order), Fourier positions of the token
//! grid.

use crate::config::ModelConfig;
use crate::voxel::CHANNELS;
use candle_core::{Result, Tensor};

/// Fourier bands per axis of [`fourier_positions`] at most: frequencies pi, 2 pi, 4 pi, 8 pi over the grid.
pub const FOURIER_BANDS: usize = 4;

/// The channel-first grid `[b, f, n, n, n]` in patches of `p^3` voxels, channels last:
/// `[b, q, q, q, p, p, p, f]` with `q = n / p` (the token order of the perceiver). For data (the
/// observed voxels, which need no gradient) a direct loop that walks the grid in order, reading
/// the channels' rows side by side and writing each voxel's channels together, instead of
/// candle's 8-D strided copy (docs/benchmarks.md has what it cost). A tracked input (the
/// gradient checks) takes the reshape-permute composition, which has a backward.
pub fn patchify(voxels: &Tensor, p: usize) -> Result<Tensor> {
    let (b, f, n, _, _) = voxels.dims5()?;
    let q = n / p;
    if voxels.track_op() || voxels.dtype() != candle_core::DType::F32 || !voxels.device().is_cpu() {
        return voxels
            .reshape(vec![b, f, q, p, q, p, q, p])?
            .permute(vec![0, 2, 4, 6, 3, 5, 7, 1])?
            .contiguous()?
            .reshape(vec![b, q, q, q, p, p, p, f]);
    }
    // read in place (a contiguous grid is every observed batch; anything else is copied first)
    let voxels = voxels.contiguous()?;
    let (storage, layout) = voxels.storage_and_layout();
    let src: &[f32] = crate::kernels::slice(crate::kernels::cpu(&storage, "patchify")?, layout)?;
    let n3 = n * n * n;
    if src.len() != b * f * n3 {
        candle_core::bail!("patchify: {} voxel values for [{b}, {f}, {n}, {n}, {n}]", src.len());
    }
    // every element written: the loop visits each voxel of each sample once and writes its f channels
    let mut dst = crate::kernels::filled_by_kernel::<f32>(src.len());
    for bi in 0..b {
        let s = &src[bi * f * n3..(bi + 1) * f * n3];
        let d = &mut dst[bi * f * n3..(bi + 1) * f * n3];
        for x in 0..n {
            let (qx, px) = (x / p, x % p);
            for y in 0..n {
                let (qy, py) = (y / p, y % p);
                let from = (x * n + y) * n;
                if f == CHANNELS {
                    // the channels' rows of this (x, y) line, each n long: no bounds check per value
                    let line: [&[f32]; CHANNELS] = std::array::from_fn(|c| &s[c * n3 + from..][..n]);
                    for z in 0..n {
                        let (qz, pz) = (z / p, z % p);
                        let at = ((((qx * q + qy) * q + qz) * p + px) * p + py) * p + pz;
                        let o: &mut [f32; CHANNELS] =
                            (&mut d[at * CHANNELS..][..CHANNELS]).try_into().expect("CHANNELS values");
                        for c in 0..CHANNELS {
                            o[c] = line[c][z];
                        }
                    }
                    continue;
                }
                // channel by channel: each channel's row of the line is read in order, and the
                // line's voxels (n * f values) stay in the cache while they are written
                let at: Vec<usize> = (0..n)
                    .map(|z| ((((qx * q + qy) * q + z / p) * p + px) * p + py) * p + z % p)
                    .map(|a| a * f)
                    .collect();
                for c in 0..f {
                    for (&a, &v) in at.iter().zip(&s[c * n3 + from..][..n]) {
                        d[a + c] = v;
                    }
                }
            }
        }
    }
    Tensor::from_vec(dst, vec![b, q, q, q, p, p, p, f], voxels.device())
}

/// Bands per axis for a config: at most [`FOURIER_BANDS`], as many as fit in the token (6 channels
/// a band), and none finer than one half-cycle per token (`2^k <= q`).
pub fn fourier_bands(cfg: &ModelConfig) -> usize {
    let q = (cfg.grid / cfg.patch).max(1);
    let finest = (usize::BITS - 1 - q.leading_zeros()) as usize + 1; // floor(log2 q) + 1
    FOURIER_BANDS.min(cfg.token_dim / 6).min(finest)
}

/// `[1, lang_len + tokens, token_dim]`: zero on the language positions; on voxel token
/// `(ix, iy, iz)` (the patchify order), `sin` and `cos` of `2^k pi u` for each axis's centre
/// `u = (i + 0.5) / q` and `k <` [`fourier_bands`], in the first `6 * bands` channels.
///
/// Difference from PerAct, whose positions are learned only: with 10-40x fewer iterations a
/// learned embedding initialised at N(0, 0.02) tells the decoder almost nothing about where a
/// token is, and the translation head must find targets in free space (above a handle, over a
/// rack) by position. The learned embedding is kept and adds to these.
pub fn fourier_positions(cfg: &ModelConfig, dev: &candle_core::Device) -> Result<Tensor> {
    let td = cfg.token_dim;
    let q = cfg.grid / cfg.patch;
    let seq = cfg.lang_len + cfg.tokens();
    let mut v = vec![0f32; seq * td];
    let nb = fourier_bands(cfg);
    for ix in 0..q {
        for iy in 0..q {
            for iz in 0..q {
                let t = (ix * q + iy) * q + iz;
                let row = &mut v[(cfg.lang_len + t) * td..][..td];
                for (a, i) in [ix, iy, iz].into_iter().enumerate() {
                    let u = (i as f32 + 0.5) / q as f32;
                    for k in 0..nb {
                        let w = std::f32::consts::PI * (1u32 << k) as f32 * u;
                        let c = (a * nb + k) * 2;
                        row[c] = w.sin();
                        row[c + 1] = w.cos();
                    }
                }
            }
        }
    }
    Tensor::from_vec(v, (1, seq, td), dev)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// The direct patchify loop (data) gives exactly the reshape-permute composition (tracked).
    #[test]
    fn patchify_loop_equals_the_composition() {
        let dev = Device::Cpu;
        // the grid's channels (the fast path) and another count (the channel-by-channel path of
        // the lifted teacher features)
        for (n, p, f) in [(8, 2, CHANNELS), (8, 4, CHANNELS), (12, 3, CHANNELS), (8, 4, 7), (12, 3, 13)] {
            let vox = Tensor::arange(0f32, (2 * f * n * n * n) as f32, &dev).unwrap().reshape((2, f, n, n, n)).unwrap();
            let fast = patchify(&vox, p).unwrap();
            let var = candle_core::Var::from_tensor(&vox).unwrap();
            let slow = patchify(var.as_tensor(), p).unwrap();
            assert_eq!(fast.dims(), slow.dims());
            let (a, b): (Vec<f32>, Vec<f32>) =
                (fast.flatten_all().unwrap().to_vec1().unwrap(), slow.flatten_all().unwrap().to_vec1().unwrap());
            assert_eq!(a, b, "n {n}, p {p}, f {f}");
            // token (0, 0, 1), voxel (0, 0, 0), channel 1: grid voxel (0, 0, p) of channel 1
            assert_eq!(a[p * p * p * f + 1], (n * n * n + p) as f32);
        }
    }

    #[test]
    fn fourier_positions_are_zero_on_language_and_distinct_on_voxel_tokens() {
        let cfg = crate::config::setting::load_model("tiny").unwrap();
        let f = fourier_positions(&cfg, &candle_core::Device::Cpu).unwrap();
        let (q, td, l) = (cfg.grid / cfg.patch, cfg.token_dim, cfg.lang_len);
        let v: Vec<Vec<f32>> = f.squeeze(0).unwrap().to_vec2().unwrap();
        assert_eq!(v.len(), l + q * q * q);
        assert!(v[..l].iter().flatten().all(|&x| x == 0.0));
        // token (ix, iy, iz) = (1, 0, 2): x band 0 is sin/cos(pi * 1.5 / q), z band 1 is 2 pi * 2.5 / q
        let row = &v[l + q * q + 2];
        let u = |i: f32| (i + 0.5) / q as f32;
        assert!((row[0] - (std::f32::consts::PI * u(1.0)).sin()).abs() < 1e-6);
        assert!((row[1] - (std::f32::consts::PI * u(1.0)).cos()).abs() < 1e-6);
        let nb = fourier_bands(&cfg);
        assert!(nb >= 2, "tiny has {nb} bands");
        let zb1 = (2 * nb + 1) * 2;
        assert!((row[zb1] - (2.0 * std::f32::consts::PI * u(2.0)).sin()).abs() < 1e-6);
        assert!(row[6 * nb..].iter().all(|&x| x == 0.0));
        assert!(6 * nb <= td);
        let cpu = crate::config::setting::load_model("cpu").unwrap();
        assert_eq!(fourier_bands(&cpu), 4, "cpu: 8 tokens an axis, 64 channels");
        for a in l..v.len() {
            for b in a + 1..v.len() {
                let d: f32 = v[a].iter().zip(&v[b]).map(|(x, y)| (x - y).powi(2)).sum();
                assert!(d > 1e-3, "tokens {a} and {b} share a position code");
            }
        }
    }

    #[test]
    fn patchify_and_unpatchify_address_the_same_voxels() {
        let dev = Device::Cpu;
        let (b, q, p, f) = (1usize, 2usize, 3usize, 2usize);
        let n = q * p;
        // channel-first grid whose value is (channel, flat voxel index) encoded as c * 1000 + i
        let vals: Vec<f32> = (0..f).flat_map(|c| (0..n * n * n).map(move |i| (c * 1000 + i) as f32)).collect();
        let x = Tensor::from_vec(vals, (b, f, n, n, n), &dev).unwrap();
        let patches = x
            .reshape(vec![b, f, q, p, q, p, q, p])
            .unwrap()
            .permute(vec![0, 2, 4, 6, 3, 5, 7, 1])
            .unwrap()
            .reshape((b, q * q * q, p * p * p * f))
            .unwrap();
        let got: Vec<Vec<f32>> = patches.squeeze(0).unwrap().to_vec2().unwrap();
        // token (qx, qy, qz), entry ((px p + py) p + pz) f + c is voxel (qx p + px, ...) of channel c
        let mut logits = vec![0f32; q * q * q * p * p * p];
        for (tok, row) in got.iter().enumerate() {
            let (qx, qy, qz) = (tok / (q * q), tok / q % q, tok % q);
            for k in 0..p * p * p {
                let (px, py, pz) = (k / (p * p), k / p % p, k % p);
                let voxel = ((qx * p + px) * n + (qy * p + py)) * n + (qz * p + pz);
                for c in 0..f {
                    assert_eq!(row[k * f + c], (c * 1000 + voxel) as f32);
                }
                // a logit that names its voxel, laid out as the translation head emits it
                logits[tok * p * p * p + k] = voxel as f32;
            }
        }
        // unpatchify as `forward` does: the grid position of every logit must be its voxel
        let grid = Tensor::from_vec(logits, (b, q * q * q, p * p * p), &dev)
            .unwrap()
            .reshape(vec![b, q, q, q, p, p, p])
            .unwrap()
            .permute(vec![0, 1, 4, 2, 5, 3, 6])
            .unwrap()
            .reshape((b, n * n * n))
            .unwrap();
        let g: Vec<f32> = grid.squeeze(0).unwrap().to_vec1().unwrap();
        let want: Vec<f32> = (0..n * n * n).map(|i| i as f32).collect();
        assert_eq!(g, want);
    }
}
