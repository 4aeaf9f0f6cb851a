//! `train --gpus N`: the launcher of a data-parallel run (`train::dist`). This process is rank 0
//! on `cuda:0`; it makes an NCCL id and starts ranks 1..N as copies of its own command line with
//! `--rank r` (GPU `cuda:r`), the id in the environment, demonstrations not recorded again and
//! their run folders under `<run>/ranks/<r>`. It waits for them after its own training and fails
//! if any of them failed. A rank started that way joins the communicator here too.

use crate::train::dist::Ranks;
use anyhow::Result;
use std::path::{Path, PathBuf};

/// This process's rank, its run folder, and the ranks it started (the launcher only).
pub struct Gpus {
    pub ranks: Ranks,
    pub run_dir: PathBuf,
    children: Vec<(usize, std::process::Child)>,
}

impl Gpus {
    /// Wait for the ranks this process started; an error names the first that failed.
    pub fn wait(mut self) -> Result<()> {
        let children = std::mem::take(&mut self.children);
        for (r, mut c) in children {
            let status = c.wait()?;
            if !status.success() {
                anyhow::bail!("--gpus: rank {r} exited with {status}");
            }
        }
        Ok(())
    }
}

/// A launcher that fails before waiting for its ranks stops them: they would wait for it in
/// NCCL's next collective for ever. (A launcher killed outright leaves them to the scheduler.)
impl Drop for Gpus {
    fn drop(&mut self) {
        for (_, c) in self.children.iter_mut() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// The run folder of rank `r` of a run in `run_dir`.
#[cfg_attr(not(feature = "nccl"), allow(dead_code))]
pub fn rank_dir(run_dir: &Path, r: usize) -> PathBuf {
    if r == 0 {
        run_dir.to_path_buf()
    } else {
        run_dir.join("ranks").join(r.to_string())
    }
}

/// The launcher's arguments for a rank it starts: without `--run` and `--no-record`, which the
/// launcher sets for it.
#[cfg_attr(not(feature = "nccl"), allow(dead_code))]
pub fn rank_args(args: impl Iterator<Item = String>) -> Vec<String> {
    let mut out = Vec::new();
    let mut skip_value = false;
    for a in args {
        if std::mem::take(&mut skip_value) {
            continue;
        }
        match a.as_str() {
            "--run" => skip_value = true,
            "--no-record" => {}
            s if s.starts_with("--run=") => {}
            _ => out.push(a),
        }
    }
    out
}

/// One process (`--gpus 1`), the launcher (`--gpus N`, no `--rank`) or a started rank.
/// `gpus` and `rank` are `train`'s `--gpus` and (hidden) `--rank`.
pub fn start(gpus: usize, rank: Option<usize>, run_dir: &Path) -> Result<Gpus> {
    if gpus <= 1 {
        return Ok(Gpus { ranks: Ranks::single(), run_dir: run_dir.to_path_buf(), children: Vec::new() });
    }
    join(gpus, rank, run_dir)
}

#[cfg(not(feature = "nccl"))]
fn join(gpus: usize, _rank: Option<usize>, _run_dir: &Path) -> Result<Gpus> {
    // `Ranks::check_gpus` refused this before anything started
    anyhow::bail!("--gpus {gpus}: this binary was built without the `nccl` feature")
}

#[cfg(feature = "nccl")]
fn join(gpus: usize, rank: Option<usize>, run_dir: &Path) -> Result<Gpus> {
    let dev = crate::device::current();
    if let Some(r) = rank {
        if r == 0 || r >= gpus {
            anyhow::bail!("--rank {r}: give 1 to {} (the launcher is rank 0)", gpus - 1);
        }
        let dir = rank_dir(run_dir, r);
        std::fs::create_dir_all(&dir)?;
        return Ok(Gpus { ranks: Ranks::join(r, gpus, &dev)?, run_dir: dir, children: Vec::new() });
    }
    if !crate::device::describe().starts_with("cuda:0") {
        anyhow::bail!("--gpus {}: ranks run on cuda:0 .. cuda:{}; give --device cuda", gpus, gpus - 1);
    }
    let id = Ranks::new_id()?;
    let exe = std::env::current_exe()?;
    let args = rank_args(std::env::args().skip(1));
    let mut children = Vec::new();
    for r in 1..gpus {
        std::fs::create_dir_all(rank_dir(run_dir, r))?;
        let log = std::fs::File::create(rank_dir(run_dir, r).join("rank.log"))?;
        let child = std::process::Command::new(&exe)
            .args(&args)
            .args(["--rank", &r.to_string(), "--no-record", "--run", &run_dir.to_string_lossy()])
            .env(crate::train::dist::ID_ENV, &id)
            .stdout(log.try_clone()?)
            .stderr(log)
            .spawn()?;
        children.push((r, child));
    }
    // rank 0 joins last: NCCL's init waits for every rank
    std::env::set_var(crate::train::dist::ID_ENV, &id);
    let ranks = Ranks::join(0, gpus, &dev)?;
    Ok(Gpus { ranks, run_dir: run_dir.to_path_buf(), children })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_rank_gets_the_launchers_flags_less_the_run_folder_and_recording() {
        let args = ["train", "--setting", "kitchen-joint", "--run", "runs/x", "--gpus", "2", "--no-record", "--run=y"];
        let got = rank_args(args.iter().map(|s| s.to_string()));
        assert_eq!(got, ["train", "--setting", "kitchen-joint", "--gpus", "2"]);
        assert_eq!(rank_dir(Path::new("runs/x"), 0), PathBuf::from("runs/x"));
        assert_eq!(rank_dir(Path::new("runs/x"), 3), PathBuf::from("runs/x/ranks/3"));
    }
}
