//! A first stage shared between runs. Six methods train their first stage exactly as PerAct would:
//! FT, ER, LwF, iCaRL, PODNet and M2Distill have no replay memory yet, no previous model to
//! distil from, the plain model and the cross-entropy alone. For one setting and seed their
//! first-stage weights and LAMB moments are the same bits (`tests/sweep.rs` checks all six on the
//! tiny model; on kitchen-5-1 seed 0 the stage-1 checkpoints of ER, PODNet, M2Distill and iCaRL
//! have the same md5). Likewise NBAgent's variants that differ only in SRD or the memory size
//! (the ablations `no-srd`, `lambda2-v`, `memN`) train the first stage of the shipped run.
//! [`Strategy::first_stage`] gives each method's key. Class-incremental benchmarks share the base
//! stage between methods for this reason; here a run takes it from another run with its key
//! instead of training it again, which saves 6,000 of kitchen-5-1's 16,000 iterations a run.
//!
//! The donor may also be a run of another setting whose first stage is this one's (the same keys
//! but those of the later stages: kitchen-5-5 takes kitchen-5-1's, living-6-2 living-6-3's).
//!
//! The bits are not taken on trust. The donor must be a run of the same setting (every key but
//! the method, the methods' tables, the memory size and the later stages), of a method with the
//! same first-stage key, with that stage finished and evaluated, trained on the same SIMD level, thread count and
//! device. The recipient
//! then trains its own first [`verify_iterations`] iterations and compares every logged loss term,
//! learning rate and gradient norm with the donor's log, exactly; only if all agree does it copy
//! the donor's final first-stage checkpoint and log. (Another commit that gives other bits is
//! caught here.) Its run directory is then exactly that of a run killed after the first stage's
//! last iteration, before its evaluation: the stage is evaluated again by this run (under a minute on
//! kitchen-5-1), so the evaluation, the simulator and the test
//! episodes are this run's own. `first_stage.json` records the donor, and `provenance.json` lists
//! the processes that trained the donor's first stage before this run's own.

use super::start::Run;
use crate::config::setting::Setting;
use crate::provenance::Provenance;
#[cfg(doc)]
use crate::strategy::Strategy;
use crate::train::checkpoint;
use crate::train::step::LogLine;
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};

/// The file in a run directory that names the run its first stage came from.
pub const FILE: &str = "first_stage.json";

/// What `first_stage.json` holds.
pub type Record = crate::eval::records::FirstStage;

/// A run that can give `setting` its first stage.
#[derive(Debug, Clone)]
pub struct Donor {
    pub dir: PathBuf,
    pub method: String,
    /// Its final first-stage checkpoint.
    pub checkpoint: PathBuf,
    pub provenance: Vec<Provenance>,
}

/// The iterations a recipient trains itself before it compares: the first multiple of the
/// setting's `log_every` at or above 20, at most half the first stage; `None` when that leaves
/// no logged line (nothing to compare, so nothing is shared).
pub fn verify_iterations(setting: &Setting) -> Option<u64> {
    let every = setting.train.log_every.max(1);
    let n = setting.stages.first()?.iterations;
    let v = 20u64.div_ceil(every) * every;
    let v = v.min(n / 2 / every * every);
    (v >= every && v < n).then_some(v)
}

/// Keys of a setting that describe only what comes after its first stage (or only name it): two
/// settings that differ in them alone train the same first stage (kitchen-5-1 and kitchen-5-5,
/// living-6-3 and living-6-2 in task order 1). `stages` is compared by its first entry.
const LATER_STAGES_ONLY: [&str; 6] = ["name", "description", "skills", "step", "step_iterations", "orders"];

/// The setting as JSON without what does not reach a first stage beyond the method's key: the
/// method, every method's table (what of them does is in the key), the memory size (read from
/// the second stage on) and [`LATER_STAGES_ONLY`], with the stages cut to the first.
fn first_stage_part(setting: &Setting) -> Result<serde_json::Map<String, serde_json::Value>> {
    let tables: Vec<&str> = crate::strategy::METHODS.iter().flat_map(|m| m.options.iter().map(|o| o.0)).collect();
    let serde_json::Value::Object(mut o) = serde_json::to_value(setting)? else { bail!("a setting is a JSON object") };
    o.retain(|k, _| {
        k != "method" && k != "memory" && !tables.contains(&k.as_str()) && !LATER_STAGES_ONLY.contains(&k.as_str())
    });
    if let Some(serde_json::Value::Array(stages)) = o.get_mut("stages") {
        stages.truncate(1);
    }
    Ok(o)
}

/// Can run `dir` give `setting` its first stage, trained on `threads` threads here? The donor, or
/// an error naming what stands in the way.
pub fn check(dir: &Path, setting: &Setting, threads: usize, evaluate: bool) -> Result<Donor> {
    let Some(key) = crate::strategy::for_method(setting)?.first_stage() else {
        bail!("--method {}: its first stage is not shared ({})", setting.method, sharers(setting));
    };
    if verify_iterations(setting).is_none() {
        bail!(
            "the first stage of {} has {} iterations: too few to check a donor's bits against (log_every = {})",
            setting.name,
            setting.stages[0].iterations,
            setting.train.log_every
        );
    }
    let path = dir.join("setting.json");
    let text = std::fs::read_to_string(&path).with_context(|| format!("{} is not a run directory", dir.display()))?;
    let stored = crate::strategy::stored_setting(&text, &crate::config::Source(path.clone()))?;
    match crate::strategy::for_method(&stored)?.first_stage() {
        None => {
            bail!(
                "{} is a run of {}, whose first stage is not shared ({})",
                dir.display(),
                stored.method,
                sharers(setting)
            )
        }
        Some(k) if k != key => bail!(
            "{} is a run of {} ({}), whose first stage is not shared with this one's ({key})",
            dir.display(),
            crate::strategy::run_label(&stored),
            k
        ),
        Some(_) => {}
    }
    let (a, b) = (first_stage_part(&stored)?, first_stage_part(setting)?);
    let mut keys: Vec<&String> = b.keys().filter(|k| a.get(*k) != b.get(*k)).collect();
    keys.extend(a.keys().filter(|k| !b.contains_key(*k)));
    if !keys.is_empty() {
        bail!("{} is a run of another setting (differs in {keys:?}; see its setting.json)", dir.display());
    }
    let n = setting.stages[0].iterations;
    let ck = checkpoint::stage_dir(dir, 0, n);
    let st = checkpoint::read_state(&ck)
        .with_context(|| format!("{} has not finished its first stage ({} iterations)", dir.display(), n))?;
    let evals = st.extra.get("evals").and_then(|e| e.as_array()).map_or(0, |e| e.len());
    if st.stage != 0 || st.iteration != n || !st.stage_done || (evaluate && evals == 0) {
        bail!("{}: {} is not a finished, evaluated first stage", dir.display(), ck.display());
    }
    let ppath = dir.join("provenance.json");
    let ptext = std::fs::read_to_string(&ppath).with_context(|| format!("cannot read {}", ppath.display()))?;
    let provenance: Vec<Provenance> =
        serde_json::from_str(&ptext).with_context(|| format!("{}: not a provenance list", ppath.display()))?;
    let here = Provenance::current(threads);
    if let Some(p) = provenance.iter().find(|p| !p.same_bits(&here)) {
        bail!(
            "{} was trained as {} ({}), this is {} ({}): other kernels or another thread count give other bits",
            dir.display(),
            p.describe(),
            p.device,
            here.describe(),
            here.device
        );
    }
    let logged = logged_bits(dir, n)?.len() as u64;
    if logged < n / setting.train.log_every.max(1) {
        bail!("{}: its log holds {logged} lines of the first stage, fewer than its {n} iterations give", dir.display());
    }
    Ok(Donor { dir: dir.to_path_buf(), method: stored.method, checkpoint: ck, provenance })
}

/// The methods that share their first stage, at their default options, for `setting`.
fn sharers(setting: &Setting) -> String {
    let names: Vec<&str> = crate::strategy::METHODS
        .iter()
        .filter(|m| {
            let mut s = setting.clone();
            s.method = m.name.to_string();
            s.options.clear();
            let ok = crate::strategy::check_setting(&mut s, &crate::config::Source(PathBuf::new())).is_ok();
            ok && (m.build)(&s).first_stage().is_some()
        })
        .map(|m| m.name)
        .collect();
    format!(
        "those that are: {}; C-LoRA only with C-LoRA's runs, NBAgent with those of its own SEP and SSR options",
        names.join(", ")
    )
}

/// A donor for the run of `setting` in `own` among the other run directories beside it: the first
/// in name order that [`check`] accepts. Candidates with the same first stage and seed that it
/// refuses are reported with the reason.
pub fn find(own: &Path, setting: &Setting, threads: usize, evaluate: bool, label: &str) -> Option<Donor> {
    if !crate::strategy::for_method(setting).is_ok_and(|s| s.first_stage().is_some())
        || verify_iterations(setting).is_none()
    {
        return None;
    }
    let root = own.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(root)
        .ok()?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.join("setting.json").is_file())
        .collect();
    dirs.sort();
    for d in dirs.iter().filter(|d| d.file_name() != own.file_name()) {
        if !is_candidate(d, setting) {
            continue;
        }
        match check(d, setting, threads, evaluate) {
            Ok(donor) => return Some(donor),
            Err(e) => eprintln!("{label}not sharing the first stage of {}: {e:#}", d.display()),
        }
    }
    None
}

/// Is run `dir` one that could give `setting` its first stage, before the checks: a run of a
/// setting that [`would_share`] it, with that stage finished (a run of another setting or method,
/// or one still in its first stage, is passed over without a word)?
fn is_candidate(dir: &Path, setting: &Setting) -> bool {
    let Ok(text) = std::fs::read_to_string(dir.join("setting.json")) else { return false };
    let Ok(stored) = crate::strategy::stored_setting(&text, &crate::config::Source(dir.join("setting.json"))) else {
        return false;
    };
    let ck = checkpoint::stage_dir(dir, 0, setting.stages[0].iterations);
    would_share(&stored, setting) && checkpoint::read_state(&ck).is_ok_and(|st| st.stage_done)
}

/// Would a run of `run` take its first stage from a run of `donor` once that one has finished
/// it: the same first stage (the setting but its later stages, [`first_stage_part`]) and seed, a
/// method whose first stage is shared with the same key, and enough iterations to check the bits
/// ([`verify_iterations`])? What [`find`] asks of a run on disk before [`check`]; `sweep
/// --dry-run` asks it of the runs planned before this one.
pub fn would_share(donor: &Setting, run: &Setting) -> bool {
    let key = |s: &Setting| crate::strategy::for_method(s).ok().and_then(|m| m.first_stage());
    let same_first = matches!((first_stage_part(donor), first_stage_part(run)), (Ok(a), Ok(b)) if a == b);
    let theirs = key(donor);
    same_first && donor.seed == run.seed && theirs.is_some() && theirs == key(run) && verify_iterations(run).is_some()
}

/// The first stage's lines of a run's log up to iteration `v`, as text without the it/s (the
/// last field): compared as written, so that two values differ if their bits do.
fn logged_bits(dir: &Path, v: u64) -> Result<Vec<String>> {
    let p = dir.join("train_log.jsonl");
    let text = std::fs::read_to_string(&p).with_context(|| format!("cannot read {}", p.display()))?;
    let mut out = Vec::new();
    for l in text.lines().filter(|l| !l.trim().is_empty()) {
        let x: LogLine = serde_json::from_str(l).with_context(|| format!("{}: not a log line: {l}", p.display()))?;
        if x.stage == 0 && x.iter <= v {
            let cut = l.find(",\"it_s\"").with_context(|| format!("{}: a log line without it_s: {l}", p.display()))?;
            out.push(l[..cut].to_string());
        }
    }
    Ok(out)
}

/// Compare this run's log of its first `v` iterations with the donor's, every field but it/s.
fn compare_logs(donor: &Donor, run_dir: &Path, v: u64) -> Result<()> {
    let (ours, theirs) = (logged_bits(run_dir, v)?, logged_bits(&donor.dir, v)?);
    if ours.is_empty() || ours.len() != theirs.len() {
        bail!("{} logged lines of the first {v} iterations here, {} in the donor", ours.len(), theirs.len());
    }
    for (a, b) in ours.iter().zip(&theirs) {
        if a != b {
            let it = serde_json::from_str::<serde_json::Value>(&format!("{a}}}"))
                .map(|l| l["iter"].clone())
                .unwrap_or_default();
            bail!("at iteration {it} the log differs: here {a}}}, in the donor {b}}}");
        }
    }
    Ok(())
}

/// Copy directory `from` to `to` under a temporary name, then rename it into place.
fn copy_dir(from: &Path, to: &Path) -> Result<()> {
    let name = to.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = to.with_file_name(format!(".{name}.tmp-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp)?;
    for e in std::fs::read_dir(from).with_context(|| format!("cannot read {}", from.display()))? {
        let e = e?;
        std::fs::copy(e.path(), tmp.join(e.file_name()))
            .with_context(|| format!("cannot copy {}", e.path().display()))?;
    }
    if to.exists() {
        std::fs::remove_dir_all(to)?;
    }
    std::fs::rename(&tmp, to)?;
    Ok(())
}

/// Take the donor's first stage into `run`, whose log holds its own first `v` iterations: compare
/// them, and if they agree make the run directory that of a run killed after the first stage's
/// last iteration (the donor's checkpoint and log, this run's method), which `run` then resumes.
/// `Ok(false)`, with nothing changed, when the bits differ.
pub fn adopt(run: &mut Run, donor: &Donor, v: u64) -> Result<bool> {
    let root = run.opts.run_dir.clone();
    if let Err(why) = compare_logs(donor, &root, v) {
        eprintln!("{}first stage not taken from {}: {why:#}; training it here", run.opts.label, donor.dir.display());
        return Ok(false);
    }
    let n = run.setting.stages[0].iterations;
    let to = checkpoint::stage_dir(&root, 0, n);
    copy_dir(&donor.checkpoint, &to)?;
    // the state of a run killed before the stage's evaluation: the donor's stage summary, no
    // evaluation yet (this run evaluates the stage itself), this run's method
    let mut st = checkpoint::read_state(&to)?;
    st.method = run.setting.method.clone();
    st.setting = run.setting.name.clone();
    st.stage_done = false;
    let get = |k: &str| st.extra.get(k).cloned().unwrap_or(serde_json::Value::Null);
    st.extra = serde_json::json!({
        "stages": get("stages"),
        "evals": [],
        "owners": get("owners"),
        "eval_seconds": 0.0,
    });
    checkpoint::update_state(&to, &st)?;
    // the donor's log of the stage (its first v lines are this run's, bit for bit)
    let text = std::fs::read_to_string(donor.dir.join("train_log.jsonl"))?;
    let lines: Vec<&str> = text
        .lines()
        .filter(|l| serde_json::from_str::<LogLine>(l).is_ok_and(|x| x.stage == 0 && x.iter <= n))
        .collect();
    crate::util::write_atomic(&root.join("train_log.jsonl"), format!("{}\n", lines.join("\n")).as_bytes())?;
    let record = Record {
        from: donor.dir.clone(),
        method: donor.method.clone(),
        checkpoint: checkpoint::dir_name(0, n),
        verified_iterations: v,
    };
    crate::util::write_atomic(&root.join(FILE), &serde_json::to_vec_pretty(&record)?)?;
    // who computed these bits: the donor's processes, then this run's
    let mut provenance: Vec<Provenance> = donor.provenance.clone();
    for p in &run.provenance {
        if !provenance.contains(p) {
            provenance.push(p.clone());
        }
    }
    run.provenance = provenance;
    crate::util::write_atomic(&root.join("provenance.json"), &serde_json::to_vec_pretty(&run.provenance)?)?;
    crate::util::write_atomic(&root.join("checkpoints").join("LATEST"), checkpoint::dir_name(0, n).as_bytes())?;
    // this run's own checkpoints of the iterations it trained to compare are the donor's bits too
    for e in std::fs::read_dir(root.join("checkpoints"))?.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with("stage0-") && name != checkpoint::dir_name(0, n) {
            std::fs::remove_dir_all(e.path())?;
        }
    }
    eprintln!(
        "{}first stage taken from {} ({}): its first {v} iterations gave the same bits here",
        run.opts.label,
        donor.dir.display(),
        donor.method
    );
    run.resume_from(&to)?;
    Ok(true)
}

/// The donor a run directory's first stage came from, if any.
pub fn record_of(run_dir: &Path) -> Option<Record> {
    let text = std::fs::read_to_string(run_dir.join(FILE)).ok()?;
    serde_json::from_str(&text).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn preset(name: &str) -> Setting {
        let t = crate::config::setting::PRESETS.iter().find(|p| p.0 == name).unwrap().1;
        let mut s = Setting::from_toml(t, Path::new(name)).unwrap();
        crate::strategy::check_setting(&mut s, &crate::config::Source(PathBuf::from(name))).unwrap();
        s
    }

    /// 20 iterations at kitchen-5-1's log_every of 10; a short stage compares half of itself; a
    /// stage with no logged line in its first half shares nothing.
    #[test]
    fn the_iterations_checked_follow_the_log() {
        let mut s = preset("kitchen-5-1");
        assert_eq!(verify_iterations(&s), Some(20));
        s.train.log_every = 1;
        s.stages[0].iterations = 6;
        assert_eq!(verify_iterations(&s), Some(3));
        s.train.log_every = 7;
        s.stages[0].iterations = 30;
        assert_eq!(verify_iterations(&s), Some(14));
        s.train.log_every = 10;
        assert_eq!(verify_iterations(&s), Some(10));
        s.stages[0].iterations = 15;
        assert_eq!(verify_iterations(&s), None);
    }

    /// The methods that share a first stage: the six without a first-stage difference from
    /// PerAct under one key, C-LoRA's runs under one of their own, NBAgent's SRD and memory
    /// variants under the shipped run's.
    #[test]
    fn six_methods_share_their_first_stage_and_nbagent_its_own() {
        let s = preset("kitchen-5-1");
        let key = |s: &Setting| crate::strategy::for_method(s).unwrap().first_stage();
        let names: Vec<&str> = crate::strategy::METHODS
            .iter()
            .filter(|m| m.name != "joint" && m.name != "gnfactor")
            .filter(|m| {
                let mut t = s.clone();
                t.method = m.name.to_string();
                key(&t).as_deref() == Some(crate::strategy::PERACT_FIRST_STAGE)
            })
            .map(|m| m.name)
            .collect();
        assert_eq!(names, ["ft", "er", "lwf", "icarl", "podnet", "m2distill"]);
        assert!(sharers(&s).contains("ft, er, lwf, icarl, podnet, clora, m2distill, nbagent"), "{}", sharers(&s));
        // C-LoRA: one key of its own, whatever its options (they act from the second stage)
        let mut clora = s.clone();
        clora.method = "clora".into();
        assert_eq!(key(&clora).as_deref(), Some(crate::strategy::clora::FIRST_STAGE));
        for toml in ["lambda = 0.0", "io = false", "replay = false"] {
            let mut t = clora.clone();
            t.options.insert("clora".into(), toml::from_str(toml).unwrap());
            crate::strategy::check_setting(&mut t, &crate::config::Source(PathBuf::from("x"))).unwrap();
            assert_eq!(key(&t), key(&clora), "{toml}");
        }
        // what reaches the first stage beyond the key: not the method, the tables or the memory
        let mut lwf = s.clone();
        lwf.method = "lwf".into();
        lwf.memory = 2;
        assert_eq!(first_stage_part(&lwf).unwrap(), first_stage_part(&s).unwrap());
        let mut other = s.clone();
        other.train.lr = 1e-3;
        assert_ne!(first_stage_part(&other).unwrap(), first_stage_part(&s).unwrap());
        // NBAgent: SRD's weight leaves the key, SEP's threshold and SSR do not
        let with = |table: &str, toml: &str| {
            let mut t = s.clone();
            t.options.insert(table.into(), toml::from_str(toml).unwrap());
            crate::strategy::check_setting(&mut t, &crate::config::Source(PathBuf::from("x"))).unwrap();
            key(&t)
        };
        assert!(key(&s).unwrap().starts_with("NBAgent"));
        assert_eq!(with("srd", "lambda = 0.0"), key(&s));
        assert_ne!(with("sep", "delta = 0.9"), key(&s));
        assert_ne!(with("ssr", "enabled = false"), key(&s));
    }
}
