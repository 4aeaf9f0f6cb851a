//! Data-parallel training over several GPUs: one process per GPU (`nbagent train --device cuda
//! --gpus N`), gradients all-reduced through NCCL (cudarc's bindings, candle's CUDA streams).
//!
//! Every rank draws the same batch from the same seeded stream (`batch/<stage>/<iteration>`),
//! splits it into `N` contiguous parts as the CPU path splits it over worker threads
//! (`step::batch_grads`), computes the gradients of its own part (weighted by the part's share
//! of the batch), and the sum over ranks is the gradient of the whole batch's mean loss. Every
//! rank then takes the same LAMB step, so the weights stay equal without being sent. A variable
//! that got no gradient on any rank gets none (LAMB leaves it and its moments as they are), as
//! on one device; one that got a gradient on some ranks only counts zero on the others. Rank 0
//! writes the run (logs, checkpoints, evaluation); the others write their checkpoints under
//! `<run>/ranks/<r>` and do not evaluate. NCCL sums in its own order, so N GPUs give the same
//! result as one only up to rounding.
//!
//! Without the `nccl` feature a run is one process ([`Ranks::single`]), and `--gpus` above 1 is
//! refused by name.

use anyhow::Result;
use candle_core::Tensor;

/// This process's place in a data-parallel run.
#[derive(Clone, Default)]
pub struct Ranks {
    pub rank: usize,
    pub world: usize,
    #[cfg(feature = "nccl")]
    comm: Option<std::sync::Arc<nccl::Shared>>,
}

impl std::fmt::Debug for Ranks {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Ranks {{ rank: {}, world: {} }}", self.rank, self.world)
    }
}

/// The environment variable that hands the NCCL unique id (hex) from the launcher to its ranks.
pub const ID_ENV: &str = "NBAGENT_NCCL_ID";

impl Ranks {
    /// One process, no communication.
    // the update fills the communicator field of an `nccl` build
    #[allow(clippy::needless_update)]
    pub fn single() -> Ranks {
        Ranks { rank: 0, world: 1, ..Ranks::default() }
    }

    pub fn is_single(&self) -> bool {
        self.world <= 1
    }

    /// Check `--gpus` before anything starts: 1 always; more only in an `nccl` build on CUDA.
    pub fn check_gpus(gpus: usize, on_cuda: bool) -> Result<()> {
        if gpus == 0 || gpus > 64 {
            anyhow::bail!("--gpus {gpus}: give 1 to 64");
        }
        if gpus > 1 && !cfg!(feature = "nccl") {
            anyhow::bail!(
                "--gpus {gpus}: this binary was built without the `nccl` feature (allowed here: 1); \
                 build with `cargo build --release --features nccl` (docs/gpu.md)"
            );
        }
        if gpus > 1 && !on_cuda {
            anyhow::bail!("--gpus {gpus}: data parallel runs on CUDA devices only (give --device cuda)");
        }
        Ok(())
    }

    /// A new NCCL unique id as hex, for the launcher to hand to every rank ([`ID_ENV`]).
    #[cfg(feature = "nccl")]
    pub fn new_id() -> Result<String> {
        nccl::new_id()
    }

    /// Join rank `rank` of `world` on `dev` with the id in [`ID_ENV`].
    #[cfg(feature = "nccl")]
    pub fn join(rank: usize, world: usize, dev: &candle_core::Device) -> Result<Ranks> {
        let id = std::env::var(ID_ENV).map_err(|_| anyhow::anyhow!("rank {rank}: no NCCL id in ${ID_ENV}"))?;
        let comm = nccl::Shared::join(&id, rank, world, dev)?;
        Ok(Ranks { rank, world, comm: Some(std::sync::Arc::new(comm)) })
    }

    /// The sum of `t` over every rank (the tensor itself on one process).
    pub fn all_reduce_sum(&self, t: &Tensor) -> Result<Tensor> {
        if self.is_single() {
            return Ok(t.clone());
        }
        #[cfg(feature = "nccl")]
        if let Some(c) = &self.comm {
            return Ok(t.contiguous()?.apply_op1_no_bwd(&nccl::AllReduce(c.clone()))?);
        }
        anyhow::bail!("rank {} of {}: no communicator", self.rank, self.world)
    }

    /// This rank's contiguous share of a batch of `b` samples: `(start, len)`, the sizes differing
    /// by at most one, as `step::batch_grads` splits a batch over workers.
    pub fn share(&self, b: usize) -> (usize, usize) {
        let w = self.world.max(1);
        let len = |k: usize| b / w + usize::from(k < b % w);
        ((0..self.rank).map(len).sum(), len(self.rank))
    }

    /// Sum every rank's gradients (in the optimiser's order, `like` its variables) and loss terms
    /// (`step::LossTerms::to_array`): the whole batch's.
    pub fn reduce(&self, grads: Vec<Option<Tensor>>, terms: [f64; 7], like: &[Tensor]) -> Result<Grads> {
        if self.is_single() {
            return Ok((grads, terms));
        }
        let dev = like.first().map(|t| t.device().clone()).unwrap_or(candle_core::Device::Cpu);
        // which variables got a gradient on any rank
        let has: Vec<f32> = grads.iter().map(|g| g.is_some() as u8 as f32).collect();
        let any = self.all_reduce_sum(&Tensor::from_vec(has, grads.len(), &dev)?)?.to_vec1::<f32>()?;
        let mut out = Vec::with_capacity(grads.len());
        for ((g, a), w) in grads.into_iter().zip(any).zip(like) {
            out.push(match (g, a > 0.0) {
                (_, false) => None,
                (Some(g), true) => Some(self.all_reduce_sum(&g)?),
                (None, true) => Some(self.all_reduce_sum(&w.zeros_like()?)?),
            });
        }
        let summed = self.all_reduce_sum(&Tensor::new(&terms, &dev)?)?.to_vec1::<f64>()?;
        let mut t = [0f64; 7];
        t.copy_from_slice(&summed);
        Ok((out, t))
    }
}

/// Gradients in the optimiser's order and the seven loss terms.
pub type Grads = (Vec<Option<Tensor>>, [f64; 7]);

#[cfg(feature = "nccl")]
mod nccl {
    use candle_core::cuda::cudarc::nccl::safe::{Comm, Id, ReduceOp};
    use candle_core::cuda::CudaStorage;
    use candle_core::{backend::BackendStorage, CpuStorage, CustomOp1, DType, Layout, Shape};
    use std::sync::Arc;

    /// The communicator of this rank. NCCL's communicator is used from one thread at a time
    /// here (the training loop's), which is what NCCL asks of it.
    pub struct Shared(Comm);
    // SAFETY: only the training loop's thread calls into the communicator (see above).
    unsafe impl Send for Shared {}
    // SAFETY: as for Send; `&Shared` is only used by that thread.
    unsafe impl Sync for Shared {}

    fn nccl_err(what: &str, e: impl std::fmt::Debug) -> anyhow::Error {
        anyhow::anyhow!("NCCL {what}: {e:?}")
    }

    pub fn new_id() -> anyhow::Result<String> {
        let id = Id::new().map_err(|e| nccl_err("unique id", e))?;
        Ok(id.internal().iter().map(|c| format!("{:02x}", *c as u8)).collect())
    }

    impl Shared {
        pub fn join(hex: &str, rank: usize, world: usize, dev: &candle_core::Device) -> anyhow::Result<Shared> {
            let bytes: Vec<u8> = (0..hex.len() / 2)
                .map(|i| u8::from_str_radix(&hex[2 * i..2 * i + 2], 16))
                .collect::<Result<_, _>>()
                .map_err(|_| anyhow::anyhow!("${}: not a hex NCCL id", super::ID_ENV))?;
            if bytes.len() != 128 {
                anyhow::bail!("${}: {} bytes, an NCCL id has 128", super::ID_ENV, bytes.len());
            }
            let mut internal = [0 as std::ffi::c_char; 128];
            for (d, b) in internal.iter_mut().zip(bytes) {
                *d = b as std::ffi::c_char;
            }
            let stream = dev.as_cuda_device()?.cuda_stream();
            let comm = Comm::from_rank(stream, rank, world, Id::uninit(internal)).map_err(|e| nccl_err("init", e))?;
            Ok(Shared(comm))
        }
    }

    /// Sum over ranks, out of place, on the communicator's (candle's) stream.
    pub struct AllReduce(pub Arc<Shared>);

    impl CustomOp1 for AllReduce {
        fn name(&self) -> &'static str {
            "nbagent-all-reduce"
        }

        fn cpu_fwd(&self, _: &CpuStorage, _: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
            candle_core::bail!("all-reduce: CUDA tensors only")
        }

        fn cuda_fwd(&self, s: &CudaStorage, l: &Layout) -> candle_core::Result<(CudaStorage, Shape)> {
            let Some((a, b)) = l.contiguous_offsets() else { candle_core::bail!("all-reduce: a strided tensor") };
            let dev = s.device().clone();
            let msg = |e| candle_core::Error::Msg(format!("NCCL all-reduce: {e:?}"));
            let out = match s.dtype() {
                DType::F32 => {
                    let src = s.as_cuda_slice::<f32>()?.slice(a..b);
                    // SAFETY: every element is written by the all-reduce before it is read.
                    let mut dst = unsafe { dev.alloc::<f32>(b - a) }?;
                    self.0 .0.all_reduce(&src, &mut dst, &ReduceOp::Sum).map_err(msg)?;
                    CudaStorage::wrap_cuda_slice(dst, dev)
                }
                DType::F64 => {
                    let src = s.as_cuda_slice::<f64>()?.slice(a..b);
                    // SAFETY: as above.
                    let mut dst = unsafe { dev.alloc::<f64>(b - a) }?;
                    self.0 .0.all_reduce(&src, &mut dst, &ReduceOp::Sum).map_err(msg)?;
                    CudaStorage::wrap_cuda_slice(dst, dev)
                }
                dt => candle_core::bail!("all-reduce: dtype {dt:?}"),
            };
            Ok((out, l.shape().clone()))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    #[allow(clippy::needless_update)]
    fn shares_split_a_batch_as_the_worker_threads_do() {
        for (b, w) in [(8, 2), (7, 3), (2, 4), (1, 1)] {
            let mut next = 0;
            for rank in 0..w {
                let r = Ranks { rank, world: w, ..Ranks::default() };
                let (start, len) = r.share(b);
                assert_eq!(start, next, "b {b} w {w} rank {rank}");
                assert!(len == b / w || len == b / w + 1);
                next += len;
            }
            assert_eq!(next, b);
        }
    }

    #[test]
    fn one_process_reduces_to_itself_and_gpus_are_checked() {
        let r = Ranks::single();
        let t = Tensor::new(&[1.0f32, 2.0], &candle_core::Device::Cpu).unwrap();
        let terms = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0];
        let (out, back) = r.reduce(vec![Some(t.clone()), None], terms, &[t.clone(), t.clone()]).unwrap();
        assert_eq!(out[0].as_ref().unwrap().to_vec1::<f32>().unwrap(), vec![1.0, 2.0]);
        assert!(out[1].is_none());
        assert_eq!(back, terms);
        assert!(Ranks::check_gpus(1, false).is_ok());
        assert!(Ranks::check_gpus(0, true).unwrap_err().to_string().contains("--gpus 0"));
        let e = Ranks::check_gpus(2, true).unwrap_err().to_string();
        if cfg!(feature = "nccl") {
            assert!(Ranks::check_gpus(2, false).unwrap_err().to_string().contains("--device cuda"));
        } else {
            assert!(e.contains("`nccl` feature"), "{e}");
        }
    }
}
