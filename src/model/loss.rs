//! The heads' outputs and targets, and PerAct's loss: a cross-entropy per head (translation
//! over every voxel, optionally against a Gaussian target; rotation per axis; gripper; collision),
//! each averaged over the batch.

use candle_core::{Result, Tensor, D};

/// The four heads' logits.
#[derive(Debug)]
pub struct QOutput {
    /// `[b, grid^3]`, C order over (x, y, z).
    pub translation: Tensor,
    /// `[b, 3, 72]`.
    pub rotation: Tensor,
    /// `[b, 2]` each.
    pub gripper: Tensor,
    pub collision: Tensor,
}

/// Discrete targets of a batch: flat voxel index, three rotation bins, gripper, collision.
pub struct QTargets {
    pub voxel: Tensor,
    pub rotation: Tensor,
    pub gripper: Tensor,
    pub collision: Tensor,
}

/// The Gaussian target of one demonstrated cell `v` on an `n^3` grid: `(cell, weight)` for the
/// cells within `2 sigma` of it (a ball, cut at the grid's faces), weights
/// `exp(-d^2 / (2 sigma^2))` normalised to sum to one.
pub fn gaussian_target(v: usize, n: usize, sigma: f64) -> Vec<(usize, f64)> {
    let r = (2.0 * sigma).floor() as i64;
    let (x, y, z) = ((v / (n * n)) as i64, (v / n % n) as i64, (v % n) as i64);
    let mut cells = Vec::new();
    for dx in -r..=r {
        for dy in -r..=r {
            for dz in -r..=r {
                let d2 = (dx * dx + dy * dy + dz * dz) as f64;
                let (a, b, c) = (x + dx, y + dy, z + dz);
                let inside = [a, b, c].iter().all(|&u| (0..n as i64).contains(&u));
                if inside && d2 <= 4.0 * sigma * sigma {
                    cells.push((((a * n as i64 + b) * n as i64 + c) as usize, (-d2 / (2.0 * sigma * sigma)).exp()));
                }
            }
        }
    }
    let total: f64 = cells.iter().map(|c| c.1).sum();
    cells.iter_mut().for_each(|c| c.1 /= total);
    cells
}

/// Cross-entropy of translation logits `[b, n^3]` against [`gaussian_target`]s of the target
/// cells, averaged over the batch.
fn soft_translation_ce(logits: &Tensor, voxel: &Tensor, sigma: f64) -> Result<Tensor> {
    let (b, cells) = logits.dims2()?;
    let n = (cells as f64).cbrt().round() as usize;
    if n * n * n != cells {
        candle_core::bail!("translation logits of {cells} cells are not a cube");
    }
    let mut q = vec![0f64; b * cells];
    for (i, &v) in voxel.to_vec1::<u32>()?.iter().enumerate() {
        if v as usize >= cells {
            candle_core::bail!("target cell {v} outside a {n}^3 grid");
        }
        for (c, w) in gaussian_target(v as usize, n, sigma) {
            q[i * cells + c] = w;
        }
    }
    let q = Tensor::from_vec(q, (b, cells), logits.device())?.to_dtype(logits.dtype())?;
    let lsm = candle_nn::ops::log_softmax(logits, D::Minus1)?;
    lsm.mul(&q)?.sum_all()?.neg()? / b as f64
}

/// PerAct's loss: cross-entropy of each head, summed, each averaged over the batch.
pub fn q_loss(out: &QOutput, t: &QTargets) -> Result<Tensor> {
    let [a, b, c, d] = q_loss_parts(out, t)?;
    (a + b)? + (c + d)?
}

/// The four terms of [`q_loss`]: translation, rotation (the three axes summed), gripper, collision.
pub fn q_loss_parts(out: &QOutput, t: &QTargets) -> Result<[Tensor; 4]> {
    q_loss_parts_soft(out, t, 0.0)
}

/// [`q_loss_parts`] with a Gaussian translation target of `sigma` cells (`trans_sigma`; 0 is
/// the one-hot cross-entropy of [`q_loss_parts`]).
pub fn q_loss_parts_soft(out: &QOutput, t: &QTargets, sigma: f64) -> Result<[Tensor; 4]> {
    let ce = candle_nn::loss::cross_entropy;
    let trans = if sigma > 0.0 {
        soft_translation_ce(&out.translation, &t.voxel, sigma)?
    } else {
        ce(&out.translation, &t.voxel)?
    };
    let mut rot: Option<Tensor> = None;
    for axis in 0..3 {
        let logits = out.rotation.narrow(1, axis, 1)?.squeeze(1)?.contiguous()?;
        let target = t.rotation.narrow(1, axis, 1)?.squeeze(1)?.contiguous()?;
        let l = ce(&logits, &target)?;
        rot = Some(match rot {
            Some(r) => (r + l)?,
            None => l,
        });
    }
    let rot = rot.expect("three axes");
    let grip = ce(&out.gripper.contiguous()?, &t.gripper)?;
    let coll = ce(&out.collision.contiguous()?, &t.collision)?;
    Ok([trans, rot, grip, coll])
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// The Gaussian translation target is a normalised ball of radius 2 sigma around the
    /// demonstrated cell, cut at the grid's faces; with sigma < 0.5 it is the one-hot target and
    /// the loss is PerAct's cross-entropy; its gradient is softmax minus the target, over b.
    #[test]
    fn gaussian_translation_target_and_its_gradient() {
        let n = 8;
        let v = (3 * n + 4) * n + 5;
        let g = gaussian_target(v, n, 1.0);
        // 1 + 6 (d^2 = 1) + 12 (2) + 8 (3) + 6 (4)
        assert_eq!(g.len(), 33);
        assert!((g.iter().map(|c| c.1).sum::<f64>() - 1.0).abs() < 1e-12);
        let top = g.iter().cloned().fold((0, 0.0), |a, c| if c.1 > a.1 { c } else { a });
        assert_eq!(top.0, v);
        let w = |cell: usize| g.iter().find(|c| c.0 == cell).map(|c| c.1).unwrap();
        assert!((w(v + 1) - w(v - 1)).abs() < 1e-15 && (w(v + n * n) - w(v - n)).abs() < 1e-15);
        assert!((w(v + 1) / w(v) - (-0.5f64).exp()).abs() < 1e-12);
        // in a corner only the octant inside the grid: 1 + 3 + 3 + 1 + 3
        assert_eq!(gaussian_target(0, n, 1.0).len(), 11);
        assert_eq!(gaussian_target(v, n, 0.4), vec![(v, 1.0)]);

        let dev = Device::Cpu;
        let b = 2;
        let logits = candle_core::Var::from_tensor(
            &Tensor::arange(0f64, (b * n * n * n) as f64, &dev)
                .unwrap()
                .affine(0.37, 0.0)
                .unwrap()
                .sin()
                .unwrap()
                .reshape((b, n * n * n))
                .unwrap(),
        )
        .unwrap();
        let target = Tensor::new(&[v as u32, 7], &dev).unwrap();
        let hard = candle_nn::loss::cross_entropy(logits.as_tensor(), &target).unwrap().to_scalar::<f64>().unwrap();
        let soft0 = soft_translation_ce(logits.as_tensor(), &target, 0.4).unwrap().to_scalar::<f64>().unwrap();
        assert!((hard - soft0).abs() < 1e-12, "{hard} vs {soft0}");
        let loss = soft_translation_ce(logits.as_tensor(), &target, 1.5).unwrap();
        let grad = loss.backward().unwrap().get(logits.as_tensor()).unwrap().to_vec2::<f64>().unwrap();
        let sm = candle_nn::ops::softmax(logits.as_tensor(), candle_core::D::Minus1).unwrap().to_vec2::<f64>().unwrap();
        for (i, &t) in [v, 7].iter().enumerate() {
            let mut q = vec![0f64; n * n * n];
            for (c, wt) in gaussian_target(t, n, 1.5) {
                q[c] = wt;
            }
            for c in 0..n * n * n {
                let want = (sm[i][c] - q[c]) / b as f64;
                assert!((grad[i][c] - want).abs() < 1e-12, "cell {c}: {} vs {want}", grad[i][c]);
            }
        }
    }
}
