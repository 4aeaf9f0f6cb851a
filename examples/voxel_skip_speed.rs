//! Time of the fused voxel skip (`fused::voxel_skip`) on a CPU-default batch of 4: 2048 tokens x
//! 64 voxels x 10 channels, 16 features; forward, then forward + backward.
//!
//!     cargo run --release --example voxel_skip_speed
use candle_core::{Device, Tensor, Var};
fn main() {
    let dev = Device::Cpu;
    let x = Tensor::randn(0f32, 1.0, (2048, 64, 10), &dev).unwrap();
    let wb = Var::from_tensor(&Tensor::randn(0f32, 0.5, (16, 11), &dev).unwrap()).unwrap();
    let g = Var::from_tensor(&Tensor::randn(0f32, 1.0, (2048, 16), &dev).unwrap()).unwrap();
    for _ in 0..3 {
        let t = std::time::Instant::now();
        let y = nbagent::model::fused::voxel_skip(&x, wb.as_tensor(), g.as_tensor(), 0.02).unwrap();
        let t1 = t.elapsed();
        let gr = y.sum_all().unwrap().backward().unwrap();
        let _ = gr.get(wb.as_tensor()).unwrap();
        println!("fwd {:?} fwd+bwd {:?}", t1, t.elapsed());
    }
}
