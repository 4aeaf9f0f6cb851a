//! Tests of the PerceiverIO: gradients of every head and option against central differences,
//! the shapes, the pinned weight names, SEP's slot isolation.

use super::*;
use crate::train::{Lamb, LambConfig};
use candle_core::{DType, Device};
use candle_nn::VarMap;

fn batch(cfg: &ModelConfig, b: usize, dev: &Device) -> (Tensor, Tensor, Tensor, QTargets) {
    let n = cfg.grid;
    let vox =
        crate::util::randn("perceiver_tests.rs:11", 0.0, 1.0, (b, CHANNELS, n, n, n), candle_core::DType::F32, dev)
            .unwrap();
    let prop = crate::util::randn("perceiver_tests.rs:12", 0.0, 1.0, (b, 4), candle_core::DType::F32, dev).unwrap();
    let lang = crate::util::randn(
        "perceiver_tests.rs:13",
        0.0,
        1.0,
        (b, cfg.lang_len, cfg.lang_dim),
        candle_core::DType::F32,
        dev,
    )
    .unwrap();
    let t = QTargets {
        voxel: Tensor::new(&[5u32, 4000][..b], dev).unwrap(),
        rotation: Tensor::new(&[[0u32, 36, 71], [10, 20, 30]], dev).unwrap().narrow(0, 0, b).unwrap(),
        gripper: Tensor::new(&[1u32, 0][..b], dev).unwrap(),
        collision: Tensor::new(&[0u32, 1][..b], dev).unwrap(),
    };
    (vox, prop, lang, t)
}

/// Central differences (f64, step 1e-6) against autograd for every `step`-th entry (about
/// `per_var` a variable) of the variables `keep` selects; a variable without a gradient fails
/// unless `missing_ok`. An entry whose step crosses a leaky ReLU's kink somewhere in the model
/// (its two one-sided differences disagree, which no smooth loss does at this step) is skipped,
/// not compared. Returns how many entries were checked.
fn check_grads(
    map: &VarMap,
    loss_of: &dyn Fn() -> Tensor,
    keep: &dyn Fn(&str) -> bool,
    per_var: usize,
    missing_ok: bool,
) -> usize {
    let dev = Device::Cpu;
    let grads = loss_of().backward().unwrap();
    let vars: Vec<(String, candle_core::Var)> =
        map.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    let h = 1e-6;
    let mut checked = 0;
    for (name, var) in vars.iter().filter(|(n, _)| keep(n)) {
        let g = match grads.get(var.as_tensor()) {
            Some(g) => g,
            None if missing_ok => continue,
            None => panic!("{name} has no gradient"),
        };
        let g: Vec<f64> = g.flatten_all().unwrap().to_vec1().unwrap();
        let base: Vec<f64> = var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        let shape = var.as_tensor().shape().clone();
        for i in (0..base.len()).step_by((base.len() / per_var).max(1)) {
            let at = |d: f64| {
                let mut x = base.clone();
                x[i] += d;
                var.set(&Tensor::from_vec(x, shape.clone(), &dev).unwrap()).unwrap();
                loss_of().to_scalar::<f64>().unwrap()
            };
            let (up, mid, down) = (at(h), at(0.0), at(-h));
            let numeric = (up - down) / (2.0 * h);
            var.set(&Tensor::from_vec(base.clone(), shape.clone(), &dev).unwrap()).unwrap();
            let (right, left) = ((up - mid) / h, (mid - down) / h);
            if (right - left).abs() > 1e-4 * (1.0 + right.abs()) {
                continue;
            }
            let err = (numeric - g[i]).abs() / (1.0 + numeric.abs());
            assert!(err < 1e-6, "{name}[{i}]: autograd {} vs finite difference {numeric}", g[i]);
            checked += 1;
        }
    }
    checked
}

/// The whole tiny model in f64: the translation loss's gradient with respect to the voxel
/// skip, the head and the patch layer against central differences, and the skip carries a
/// voxel's own contents to its own logit only.
#[test]
fn voxel_skip_gradients_are_right_and_local() {
    let dev = Device::Cpu;
    let cfg = ModelConfig::tiny();
    assert!(cfg.voxel_skip > 0);
    let map = VarMap::new();
    let m = PerceiverIO::new(&cfg, ModelKind::Plain, crate::model::init::seeded_builder(&map, 0, DType::F64, &dev))
        .unwrap();
    let (v, p, l, t) = batch(&cfg, 2, &dev);
    let (v, p, l) = (v.to_dtype(DType::F64).unwrap(), p.to_dtype(DType::F64).unwrap(), l.to_dtype(DType::F64).unwrap());
    let loss_of = |m: &PerceiverIO| q_loss(&m.forward(&v, &p, &l, None).unwrap(), &t).unwrap().trans;
    let keep = |n: &str| n.starts_with("skip.") || n == "trans.weight" || n == "patch.weight";
    let checked = check_grads(&map, &|| loss_of(&m), &keep, 4, false);
    assert!(checked >= 20, "{checked} entries checked");
    // with the patch embedding zeroed, the voxels reach the logits through the skip alone:
    // changing voxel (1, 2, 3) moves its own logit and no other
    let patch = map.data().lock().unwrap().get("patch.weight").unwrap().clone();
    patch.set(&patch.as_tensor().zeros_like().unwrap()).unwrap();
    let n = cfg.grid;
    let idx = (n + 2) * n + 3;
    let logits =
        |v: &Tensor| -> Vec<f64> { m.forward(v, &p, &l, None).unwrap().translation.get(0).unwrap().to_vec1().unwrap() };
    let before = logits(&v);
    let mut flat: Vec<f64> = v.flatten_all().unwrap().to_vec1().unwrap();
    for c in 0..CHANNELS {
        flat[c * n * n * n + idx] += 3.0;
    }
    let after = logits(&Tensor::from_vec(flat, v.shape(), &dev).unwrap());
    let own = (after[idx] - before[idx]).abs();
    let others = (0..before.len()).filter(|&j| j != idx).map(|j| (after[j] - before[j]).abs()).fold(0.0, f64::max);
    assert!(own > 1e-6 && others == 0.0, "own logit moved {own}, another {others}");
}

/// `voxel_conv`: the gradients through the sparse convolution into the skip are right, and
/// (patch embedding zeroed) a voxel's colour moves the logits of its 3x3x3 neighbourhood and
/// of no voxel further away.
#[test]
fn voxel_conv_gradients_are_right_and_reach_the_neighbours_only() {
    let dev = Device::Cpu;
    let cfg = ModelConfig { voxel_conv: 4, ..ModelConfig::tiny() };
    let map = VarMap::new();
    let m = PerceiverIO::new(&cfg, ModelKind::Plain, crate::model::init::seeded_builder(&map, 0, DType::F64, &dev))
        .unwrap();
    assert!(map.data().lock().unwrap().contains_key("skip.conv.weight"));
    let (v, p, l, t) = batch(&cfg, 2, &dev);
    let (v, p, l) = (v.to_dtype(DType::F64).unwrap(), p.to_dtype(DType::F64).unwrap(), l.to_dtype(DType::F64).unwrap());
    let loss_of = |m: &PerceiverIO| q_loss(&m.forward(&v, &p, &l, None).unwrap(), &t).unwrap().trans;
    let checked = check_grads(&map, &|| loss_of(&m), &|n: &str| n.starts_with("skip."), 6, false);
    assert!(checked >= 30, "{checked} entries checked");
    let patch = map.data().lock().unwrap().get("patch.weight").unwrap().clone();
    patch.set(&patch.as_tensor().zeros_like().unwrap()).unwrap();
    let n = cfg.grid;
    let (x0, y0, z0) = (4, 5, 6);
    let idx = (x0 * n + y0) * n + z0;
    let logits =
        |v: &Tensor| -> Vec<f64> { m.forward(v, &p, &l, None).unwrap().translation.get(0).unwrap().to_vec1().unwrap() };
    let before = logits(&v);
    let mut flat: Vec<f64> = v.flatten_all().unwrap().to_vec1().unwrap();
    flat[3 * n * n * n + idx] += 3.0; // red only: the voxel's own skip channels move too
    let after = logits(&Tensor::from_vec(flat, v.shape(), &dev).unwrap());
    let mut moved = 0;
    for j in 0..before.len() {
        let (x, y, z) = (j / (n * n), j / n % n, j % n);
        let near = x.abs_diff(x0) <= 1 && y.abs_diff(y0) <= 1 && z.abs_diff(z0) <= 1;
        let d = (after[j] - before[j]).abs();
        assert!(near || d == 0.0, "voxel ({x}, {y}, {z}) moved by {d}");
        moved += (near && d > 1e-9) as usize;
    }
    assert!(moved >= 20, "{moved} of the 27 neighbours moved");
}

/// `teacher_voxels`: the lifted features of the occupied voxels enter through the learnt map, whose
/// gradients (with the patch layer's and the skip's, which read its features) are right (f64);
/// the sparse map equals the dense one over a grid that is zero where nothing was lifted; and
/// (patch embedding zeroed) a voxel's lifted features move its own logit and no other's.
#[test]
fn teacher_voxels_gradients_are_right_and_local() {
    let dev = Device::Cpu;
    let cfg = ModelConfig { teacher_voxels: 3, ..ModelConfig::tiny() };
    let map = VarMap::new();
    let m = PerceiverIO::new(&cfg, ModelKind::Plain, crate::model::init::seeded_builder(&map, 0, DType::F64, &dev))
        .unwrap();
    let (v, p, l, t) = batch(&cfg, 2, &dev);
    let (v, p, l) = (v.to_dtype(DType::F64).unwrap(), p.to_dtype(DType::F64).unwrap(), l.to_dtype(DType::F64).unwrap());
    let (n, c) = (cfg.grid, crate::teacher::cache::CHANNELS);
    let total = 2 * n * n * n;
    // sample 0's voxel (2, 3, 1) and every fifth row of the batch carry features
    let idx = (2 * n + 3) * n + 1;
    let own = crate::model::input::patch_row(idx, n, cfg.patch) as u32;
    let mut rows: Vec<u32> = (0..total as u32).step_by(5).filter(|&r| r != own).collect();
    rows.push(own);
    let feats = crate::util::randn("perceiver_tests.rs:lift", 0.0, 1.0, (rows.len(), c), DType::F32, &dev).unwrap();
    let lifted = |feats: Tensor| crate::model::input::LiftedBatch {
        rows: Tensor::new(rows.as_slice(), &dev).unwrap(),
        feats: feats.to_dtype(DType::F64).unwrap(),
    };
    let lb = lifted(feats.clone());
    // a batch without them is refused, naming the key
    let err = m.forward(&v, &p, &l, None).unwrap_err().to_string();
    assert!(err.contains("teacher_voxels"), "{err}");
    let run = |lb: &crate::model::input::LiftedBatch| m.forward_with(&v, Some(lb), &p, &l, None, None).unwrap();
    let loss_of = || q_loss(&run(&lb), &t).unwrap().trans;
    let keep = |name: &str| name.starts_with("lift.") || name == "patch.weight" || name == "skip.voxel.weight";
    let checked = check_grads(&map, &loss_of, &keep, 6, false);
    assert!(checked >= 20, "{checked} entries checked");
    // sparse against dense
    let lift = m.embedding.lift.as_ref().unwrap();
    let sparse: Vec<Vec<f64>> = lift_features(lift, &lb, total).unwrap().to_vec2().unwrap();
    let dense = Tensor::zeros((total, c), DType::F64, &dev).unwrap().index_add(&lb.rows, &lb.feats, 0).unwrap();
    let dense: Vec<Vec<f64>> = lrelu(&lift.forward(&dense).unwrap()).unwrap().to_vec2().unwrap();
    assert_eq!(sparse, dense);
    // locality
    let patch = map.data().lock().unwrap().get("patch.weight").unwrap().clone();
    patch.set(&patch.as_tensor().zeros_like().unwrap()).unwrap();
    let logits =
        |lb: &crate::model::input::LiftedBatch| -> Vec<f64> { run(lb).translation.get(0).unwrap().to_vec1().unwrap() };
    let before = logits(&lb);
    let last = rows.len() - 1;
    let moved = (feats.narrow(0, last, 1).unwrap() + 3.0).unwrap();
    let changed = Tensor::cat(&[&feats.narrow(0, 0, last).unwrap(), &moved], 0).unwrap();
    let after = logits(&lifted(changed));
    let own_d = (after[idx] - before[idx]).abs();
    let others = (0..before.len()).filter(|&j| j != idx).map(|j| (after[j] - before[j]).abs()).fold(0.0, f64::max);
    assert!(own_d > 1e-6 && others == 0.0, "own logit moved {own_d}, another {others}");
}

/// `local_window`: the window holds the convolution's features of the voxels around the
/// given one, in C order over the offsets, zero outside the grid; the rotation loss's gradient
/// through it (and the convolution) is right.
#[test]
fn local_window_reads_the_features_around_the_target() {
    let dev = Device::Cpu;
    let (n, p, m): (usize, usize, usize) = (8, 4, 3);
    let h = crate::util::randn(
        "perceiver_tests.rs:144",
        0.0,
        1.0,
        (2 * (n / p).pow(3), p.pow(3), m),
        candle_core::DType::F64,
        &dev,
    )
    .unwrap();
    let hv: Vec<f64> = h.flatten_all().unwrap().to_vec1().unwrap();
    let at = [7 * n * n + 3, (2 * n + 5) * n + 6];
    let got: Vec<Vec<f64>> = window(&h, &at.map(|a| a as u32), n, p, 3).unwrap().to_vec2().unwrap();
    assert_eq!(got[0].len(), 27 * m);
    let row = |x: usize, y: usize, z: usize| ((x / p) * 2 + y / p) * 2 + z / p;
    for (i, &a) in at.iter().enumerate() {
        let (x, y, z) = (a / (n * n), a / n % n, a % n);
        let mut o = 0;
        for dx in -1i64..=1 {
            for dy in -1i64..=1 {
                for dz in -1i64..=1 {
                    let c = [x as i64 + dx, y as i64 + dy, z as i64 + dz];
                    for f in 0..m {
                        let want = if c.iter().all(|k| (0..n as i64).contains(k)) {
                            let (cx, cy, cz) = (c[0] as usize, c[1] as usize, c[2] as usize);
                            let r = row(cx, cy, cz) * p.pow(3) + ((cx % p) * p + cy % p) * p + cz % p;
                            hv[(i * n * n * n + r) * m + f]
                        } else {
                            0.0
                        };
                        assert_eq!(got[i][o * m + f], want, "sample {i} offset {o}");
                    }
                    o += 1;
                }
            }
        }
    }
    let cfg = ModelConfig { voxel_conv: 4, local_head: true, local_window: 3, ..ModelConfig::tiny() };
    let map = VarMap::new();
    let model = PerceiverIO::new(&cfg, ModelKind::Plain, crate::model::init::seeded_builder(&map, 0, DType::F64, &dev))
        .unwrap();
    let (v, pr, l, t) = batch(&cfg, 2, &dev);
    let (v, pr, l) =
        (v.to_dtype(DType::F64).unwrap(), pr.to_dtype(DType::F64).unwrap(), l.to_dtype(DType::F64).unwrap());
    let loss_of = || {
        let out = model.forward_at(&v, &pr, &l, None, Some(&t.voxel)).unwrap();
        q_loss(&out, &t).unwrap().rot
    };
    let keep = |name: &str| name.starts_with("skip.conv") || name == "pooled.hidden.weight";
    let checked = check_grads(&map, &loss_of, &keep, 8, false);
    assert!(checked >= 16, "{checked} entries checked");
}

/// `local_head`: the pooled heads read the token of the given voxel (the same outputs for two
/// voxels of one token, others for a voxel of another token, the translation argmax's token
/// without one), and the rotation loss's gradients through that gather are right (f64,
/// central differences).
#[test]
fn local_head_reads_the_target_token_and_its_gradients_are_right() {
    let dev = Device::Cpu;
    let cfg = ModelConfig { local_head: true, ..ModelConfig::tiny() };
    let map = VarMap::new();
    let m = PerceiverIO::new(&cfg, ModelKind::Plain, crate::model::init::seeded_builder(&map, 0, DType::F64, &dev))
        .unwrap();
    let (v, p, l, t) = batch(&cfg, 2, &dev);
    let (v, p, l) = (v.to_dtype(DType::F64).unwrap(), p.to_dtype(DType::F64).unwrap(), l.to_dtype(DType::F64).unwrap());
    let n = cfg.grid;
    let flat = |x: usize, y: usize, z: usize| ((x * n + y) * n + z) as u32;
    let rot = |at: Option<&Tensor>| -> Vec<f64> {
        m.forward_at(&v, &p, &l, None, at).unwrap().rotation.flatten_all().unwrap().to_vec1().unwrap()
    };
    // voxels (0,0,0) and (3,2,1) share token 0 (patch 4); (4,0,0) is in another token
    let a = rot(Some(&Tensor::new(&[flat(0, 0, 0), flat(5, 9, 13)], &dev).unwrap()));
    let same = rot(Some(&Tensor::new(&[flat(3, 2, 1), flat(5, 9, 13)], &dev).unwrap()));
    let other = rot(Some(&Tensor::new(&[flat(4, 0, 0), flat(5, 9, 13)], &dev).unwrap()));
    let r = 3 * ROTATION_BINS;
    assert_eq!(a, same);
    assert!(a[..r].iter().zip(&other[..r]).any(|(x, y)| (x - y).abs() > 1e-9), "another token, same output");
    assert_eq!(a[r..], other[r..], "the second sample's output moved with the first's voxel");
    let out = m.forward(&v, &p, &l, None).unwrap();
    let argmax = out.translation.argmax(D::Minus1).unwrap();
    assert_eq!(rot(None), rot(Some(&argmax)));
    assert!(m.forward_at(&v, &p, &l, None, Some(&Tensor::new(&[0u32], &dev).unwrap())).is_err());
    // gradients of the rotation loss with the demonstrated voxels as `at`
    let loss_of = |m: &PerceiverIO| q_loss(&m.forward_at(&v, &p, &l, None, Some(&t.voxel)).unwrap(), &t).unwrap().rot;
    // trans.weight is off the rotation loss's path when `at` is given: no gradient to check
    let keep = |n: &str| {
        n.starts_with("pooled.") || n == "trans.weight" || n == "patch.weight" || n.starts_with("decoder.attn")
    };
    let checked = check_grads(&map, &|| loss_of(&m), &keep, 3, true);
    assert!(checked >= 20, "{checked} entries checked");
}

#[test]
fn tiny_model_has_the_heads_shapes() {
    let dev = Device::Cpu;
    let cfg = ModelConfig::tiny();
    let map = VarMap::new();
    let m = PerceiverIO::new(&cfg, ModelKind::Plain, VarBuilder::from_varmap(&map, DType::F32, &dev)).unwrap();
    let (v, p, l, _) = batch(&cfg, 2, &dev);
    let out = m.forward(&v, &p, &l, None).unwrap();
    assert_eq!(out.translation.dims(), &[2, 16 * 16 * 16]);
    assert_eq!(out.rotation.dims(), &[2, 3, 72]);
    assert_eq!(out.gripper.dims(), &[2, 2]);
    assert_eq!(out.collision.dims(), &[2, 2]);
    let bad = Tensor::zeros((2, 10, 8, 8, 8), DType::F32, &dev).unwrap();
    let err = m.forward(&bad, &p, &l, None).unwrap_err().to_string();
    assert!(err.contains("want [b, 10, 16, 16, 16]"), "{err}");
}

#[test]
fn lamb_steps_lower_the_loss_on_a_fixed_batch() {
    let dev = Device::Cpu;
    let cfg = ModelConfig::tiny();
    let map = VarMap::new();
    let m = PerceiverIO::new(&cfg, ModelKind::Plain, VarBuilder::from_varmap(&map, DType::F32, &dev)).unwrap();
    let (v, p, l, t) = batch(&cfg, 2, &dev);
    let mut opt = Lamb::new(&map, LambConfig { lr: 5e-3, ..LambConfig::default() }, &|_| true).unwrap();
    let first = q_loss(&m.forward(&v, &p, &l, None).unwrap(), &t).unwrap().total().unwrap().to_scalar::<f32>().unwrap();
    for _ in 0..30 {
        let loss = q_loss(&m.forward(&v, &p, &l, None).unwrap(), &t).unwrap().total().unwrap();
        opt.backward_step(&loss).unwrap();
    }
    let last = q_loss(&m.forward(&v, &p, &l, None).unwrap(), &t).unwrap().total().unwrap().to_scalar::<f32>().unwrap();
    assert!(first.is_finite() && last.is_finite());
    assert!(last < first * 0.5, "loss {first} -> {last}");
}

#[test]
fn tiny_weight_names_are_pinned() {
    let dev = Device::Cpu;
    let cfg = ModelConfig::tiny();
    let map = VarMap::new();
    PerceiverIO::new(&cfg, ModelKind::Plain, VarBuilder::from_varmap(&map, DType::F32, &dev)).unwrap();
    let mut names: Vec<String> = map.data().lock().unwrap().keys().cloned().collect();
    names.sort();
    let block = |p: &str, ctx: bool| {
        let mut v = vec![
            format!("{p}.attn.to_k.weight"),
            format!("{p}.attn.to_out.bias"),
            format!("{p}.attn.to_out.weight"),
            format!("{p}.attn.to_q.weight"),
            format!("{p}.attn.to_v.weight"),
            format!("{p}.ff.down.bias"),
            format!("{p}.ff.down.weight"),
            format!("{p}.ff.up.bias"),
            format!("{p}.ff.up.weight"),
        ];
        if ctx {
            v.extend([format!("{p}.norm_ctx.bias"), format!("{p}.norm_ctx.weight")]);
        }
        v.extend([
            format!("{p}.norm_ff.bias"),
            format!("{p}.norm_ff.weight"),
            format!("{p}.norm_q.bias"),
            format!("{p}.norm_q.weight"),
        ]);
        v
    };
    let mut want: Vec<String> = block("cross_attn", true);
    want.extend(
        [
            "decoder.attn.to_k.weight",
            "decoder.attn.to_out.bias",
            "decoder.attn.to_out.weight",
            "decoder.attn.to_q.weight",
            "decoder.attn.to_v.weight",
            "decoder.norm_ctx.bias",
            "decoder.norm_ctx.weight",
            "decoder.norm_q.bias",
            "decoder.norm_q.weight",
            "lang.bias",
            "lang.weight",
            "latents",
            "patch.bias",
            "patch.weight",
            "pooled.hidden.bias",
            "pooled.hidden.weight",
            "pooled.norm.bias",
            "pooled.norm.weight",
            "pooled.out.bias",
            "pooled.out.weight",
            "pos",
            "proprio.bias",
            "proprio.weight",
        ]
        .map(String::from),
    );
    want.extend(block("self_attn0", false));
    want.extend(
        ["skip.gate.bias", "skip.gate.weight", "skip.voxel.bias", "skip.voxel.weight", "trans.bias", "trans.weight"]
            .map(String::from),
    );
    want.sort();
    assert_eq!(names, want);
}

#[test]
fn sep_slots_are_isolated_and_grouped() {
    let dev = Device::Cpu;
    let cfg = ModelConfig::tiny();
    let map = VarMap::new();
    let m = PerceiverIO::new(&cfg, ModelKind::Sep, VarBuilder::from_varmap(&map, DType::F32, &dev)).unwrap();
    assert!(m.has_sep());
    let names: Vec<String> = map.data().lock().unwrap().keys().cloned().collect();
    assert!(!names.contains(&"latents".to_string()));
    // every slot: its latents + (q, k, v, out) x (a, b) on cross, self_attn0 and the decoder
    for h in 0..cfg.bank_slots {
        let mine: Vec<&String> = names.iter().filter(|n| Group::of(n) == Group::Slot(h)).collect();
        assert_eq!(mine.len(), 1 + 3 * 4 * 2, "slot {h}: {mine:?}");
    }
    assert_eq!(Group::of("sep.lora.self_attn0.to_q.3.a"), Group::Slot(3));
    assert_eq!(Group::of("sep.latents.2"), Group::Slot(2));
    assert_eq!(Group::of("self_attn0.ff.up.weight"), Group::Trunk);
    assert_eq!(Group::of("decoder.attn.to_q.weight"), Group::Trunk);
    assert_eq!(Group::of("trans.bias"), Group::Io);
    let (v, p, l, t) = batch(&cfg, 2, &dev);
    assert!(m.forward(&v, &p, &l, None).is_err(), "SEP without codes must fail");
    // a batch of skill 0 and 2 gives no gradient to slots 1 and 3
    let codes = Codes::new(&[0, 2], &dev).unwrap();
    let loss = q_loss(&m.forward(&v, &p, &l, Some(&codes)).unwrap(), &t).unwrap().total().unwrap();
    let grads = loss.backward().unwrap();
    let data = map.data().lock().unwrap();
    for (name, var) in data.iter() {
        let g = grads.get(var.as_tensor());
        match Group::of(name) {
            Group::Slot(1) | Group::Slot(3) => assert!(g.is_none(), "{name} got a gradient"),
            // A of a fresh slot gets none through B = 0 only in value, not in graph
            _ => assert!(g.is_some(), "{name} got no gradient"),
        }
    }
    drop(data);
    // the samples' outputs depend on their own slot: swapping codes changes them
    let a = m.forward(&v, &p, &l, Some(&codes)).unwrap().translation;
    let b = m.forward(&v, &p, &l, Some(&Codes::new(&[1, 2], &dev).unwrap())).unwrap().translation;
    let d0 =
        (a.get(0).unwrap() - b.get(0).unwrap()).unwrap().abs().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
    let d1 =
        (a.get(1).unwrap() - b.get(1).unwrap()).unwrap().abs().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
    assert!(d0 > 0.0 && d1 == 0.0, "{d0} {d1}");
}
