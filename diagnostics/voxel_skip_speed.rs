//! Time of the fused voxel skip (`kernels::voxel_skip`) on a batch of 4: 2048 tokens x P voxels x
//! 10 channels, 16 features; forward, then forward + backward. P is 64 for the 32^3 CPU default
//! (patches of 4^3) and 512 for a 64^3 grid in patches of 8^3. The last line prints bit patterns
//! of the outputs and gradients, to check that a faster kernel computes the same bits.
//!
//!     cargo run --release --example voxel_skip_speed [P]
use candle_core::{Device, Tensor, Var};
fn main() {
    let p: usize = std::env::args().nth(1).map(|s| s.parse().expect("P")).unwrap_or(64);
    let dev = Device::Cpu;
    // fixed inputs (candle's randn is not seeded)
    let det = |n: usize, scale: f64, shape: &[usize]| {
        let t = Tensor::arange(0f32, n as f32, &dev).unwrap();
        ((t * 0.7301).unwrap().sin().unwrap() * scale).unwrap().reshape(shape).unwrap()
    };
    let x = det(2048 * p * 10, 1.0, &[2048, p, 10]);
    let wb = Var::from_tensor(&det(16 * 11, 0.5, &[16, 11])).unwrap();
    let g = Var::from_tensor(&det(2048 * 16, 1.0, &[2048, 16])).unwrap();
    let mut bits = String::new();
    for _ in 0..5 {
        let t = std::time::Instant::now();
        let y = nbagent::kernels::voxel_skip(&x, wb.as_tensor(), g.as_tensor(), 0.02).unwrap();
        let t1 = t.elapsed();
        let w = Tensor::arange(0f32, y.elem_count() as f32, &dev).unwrap().reshape(y.shape()).unwrap();
        let gr = (&y * (w.sin().unwrap())).unwrap().sum_all().unwrap().backward().unwrap();
        let dw = gr.get(wb.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let dg = gr.get(g.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        println!("fwd {:?} fwd+bwd {:?}", t1, t.elapsed());
        let yv = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let h = |v: &[f32]| v.iter().fold(0u64, |a, x| a.rotate_left(5) ^ x.to_bits() as u64);
        bits = format!("bits y {:016x} dwb {:016x} dg {:016x}", h(&yv), h(&dw), h(&dg));
    }
    println!("{bits}");
}
