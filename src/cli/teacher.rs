//! `nbagent teacher`: SSR's semantic targets ahead of training. Computes (or finds current) the
//! teacher's feature maps that training reads of a suite's training demonstrations (the frames
//! their pairs observe, the `--views` ring views; `--all`: every recorded frame and view), the
//! cache `teacher::cache` keeps next to each episode, and prints per skill how many were built
//! or read, the maps, the time, the cache's size on disk and the maps' rms. Training builds
//! a missing or stale cache itself; this command does it once for a suite (e.g. on a cluster's
//! login node, before a sweep).

use crate::teacher::cache::{self, LazyTeacher, Origin};
use anyhow::{bail, Result};
use clap::Args;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Args, Debug)]
pub struct TeacherArgs {
    /// Suite: kitchen or living_room.
    #[arg(long)]
    pub suite: String,
    /// Only these skills (comma-separated); all of the suite by default.
    #[arg(long)]
    pub skills: Option<String>,
    /// Episodes a skill: the first N training demonstrations, as training reads them (a
    /// setting's `episodes`, 20 in the shipped ones).
    #[arg(long, default_value_t = 20)]
    pub episodes: usize,
    /// Data directory (`nbagent demos --out`).
    #[arg(long, default_value = "data")]
    pub data: PathBuf,
    /// Worker threads (episodes side by side; the maps do not depend on this).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Where the teacher's weights are cached (as the text encoder's).
    #[arg(long)]
    pub cache_dir: Option<PathBuf>,
    /// Ring views a frame, as a setting's `[ssr] views` keeps them (evenly spaced; 7 in the shipped
    /// settings): only those go through the network.
    #[arg(long, default_value_t = 7)]
    pub views: usize,
    /// The keyframes training targets, as a setting's `[train] keyframes` (`no-rests` in the
    /// shipped settings, or `all`): only the frames its pairs observe go through the network.
    #[arg(long, default_value = "no-rests")]
    pub keyframes: String,
    /// Every recorded frame and every ring view instead (what any setting could read).
    #[arg(long)]
    pub all: bool,
}

pub fn run(a: TeacherArgs) -> Result<i32> {
    let skills = super::demos::select_skills(&a.suite, a.skills.as_deref())?;
    if !(1..=100_000).contains(&a.episodes) {
        bail!("--episodes {}: give 1 to 100000", a.episodes);
    }
    if let Some(t) = a.threads {
        if !(1..=1024).contains(&t) {
            bail!("--threads {t}: give 1 to 1024");
        }
    }
    if !(1..=256).contains(&a.views) {
        bail!("--views {}: give 1 to 256 (a setting's `[ssr] views`)", a.views);
    }
    let rule = match a.keyframes.as_str() {
        "all" => crate::data::KeyframeRule::All,
        "no-rests" => crate::data::KeyframeRule::NoRests,
        k => bail!("--keyframes {k:?}: give all or no-rests (a setting's `[train] keyframes`)"),
    };
    if let Some(d) = &a.cache_dir {
        crate::util::check_dir_flag("--cache-dir", d)?;
    }
    crate::util::check_dir_flag("--data", &a.data)?;
    // every skill's files first, so that a missing one is reported before any work
    let files: Vec<Vec<PathBuf>> =
        skills.iter().map(|s| crate::train::data::episode_files(&a.data, s.name, a.episodes)).collect::<Result<_>>()?;
    let threads = a.threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    crate::util::set_compute_threads(threads);
    let teacher = LazyTeacher::new(&crate::lang::cache_dir(a.cache_dir.as_deref()));
    println!(
        "{} block {} (the view upsampled 2x); training divides the maps by {}; {}; {threads} thread(s)",
        cache::NAME,
        cache::BLOCK,
        cache::SCALE,
        if a.all {
            "every recorded frame and ring view".to_string()
        } else {
            format!("{} ring view(s) of the frames the pairs observe (keyframes: {})", a.views, a.keyframes)
        }
    );
    println!();
    println!("| skill | episodes | built | read | maps | seconds | cache MB | rms |");
    println!("|---|---|---|---|---|---|---|---|");
    let start = Instant::now();
    let (mut all_views, mut all_bytes, mut all_sq, mut all_n, mut all_built) = (0usize, 0u64, 0f64, 0usize, 0usize);
    for (spec, files) in skills.iter().zip(&files) {
        let t0 = Instant::now();
        let done = crate::util::parallel_map(files.len(), threads, &|i| -> Result<(Origin, usize, f64, usize, u64)> {
            let f = &files[i];
            let bytes = std::fs::read(f).map_err(|e| anyhow::anyhow!("cannot read {}: {e}", f.display()))?;
            let ep = crate::data::episode::Episode::from_bytes(&bytes, f)?;
            let want = if a.all {
                let nv = ep.frames.view_extrinsics.len();
                cache::Wanted::new(ep.frames.steps.clone(), (0..nv).collect())
            } else {
                crate::train::data::wanted_maps(&ep, a.views, rule)
            };
            let (maps, origin) = cache::episode_maps(&teacher, f, &bytes, &ep, &want)?;
            let sq: f64 = maps.data.iter().map(|x| (x.to_f32() as f64).powi(2)).sum();
            let size = std::fs::metadata(cache::cache_path(f)).map_or(0, |m| m.len());
            Ok((origin, maps.steps.len() * maps.views.len(), sq, maps.data.len(), size))
        });
        let done = done.into_iter().collect::<Result<Vec<_>>>()?;
        let built = done.iter().filter(|d| d.0 == Origin::Built).count();
        let views: usize = done.iter().map(|d| d.1).sum();
        let sq: f64 = done.iter().map(|d| d.2).sum();
        let n: usize = done.iter().map(|d| d.3).sum();
        let size: u64 = done.iter().map(|d| d.4).sum();
        println!(
            "| {} | {} | {built} | {} | {views} | {:.1} | {:.1} | {:.4} |",
            spec.name,
            files.len(),
            files.len() - built,
            t0.elapsed().as_secs_f64(),
            size as f64 / 1e6,
            (sq / n.max(1) as f64).sqrt()
        );
        all_views += views;
        all_bytes += size;
        all_sq += sq;
        all_n += n;
        all_built += built;
    }
    println!();
    println!(
        "{} skill(s): {all_built} episode cache(s) built, {all_views} maps, {:.1} s, {:.1} MB on disk; maps' rms {:.4} \
         ({:.4} after the divisor)",
        skills.len(),
        start.elapsed().as_secs_f64(),
        all_bytes as f64 / 1e6,
        (all_sq / all_n.max(1) as f64).sqrt(),
        (all_sq / all_n.max(1) as f64).sqrt() / cache::SCALE as f64
    );
    Ok(0)
}
