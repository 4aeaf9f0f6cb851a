//! What fragmenting a skill's few demonstrations over SEP slots costs (issue 26), measured on
//! finished runs, with no training. For each NBAgent run, every test episode of a skill evaluated
//! right after the stage that learned it is taken with the slot its instruction was routed to
//! (`episodes.csv`), and with the number of that skill's training demonstrations whose instruction
//! the same bank (the stage's final checkpoint) routes to the same slot (read only, nearest key).
//! Beside each episode: the outcome of a reference run (ER, same seed) on the same test scene
//! (test episode e of a skill is the same scene for every method and seed), so the comparison is
//! paired and a skill's difficulty cancels.
//!
//!     cargo run --release --example slot_success -- NBAGENT_RUN=REFERENCE_RUN ...
//!
//! e.g. `runs/kitchen-5-1-nbagent-opened-seed0=runs/kitchen-5-1-er-seed0`. The NBAgent run needs its
//! checkpoints (`runs/`, not `results/`); the reference needs only its `episodes.csv`.
use nbagent::config::SimConfig;
use nbagent::eval::routing::training_instructions;
use nbagent::lang::TextEncoder;
use nbagent::train::checkpoint;
use std::collections::BTreeMap;
use std::path::Path;

/// One CSV line split on commas outside double quotes (the instruction column may be quoted).
fn fields(line: &str) -> Vec<String> {
    let (mut out, mut cur, mut quoted) = (Vec::new(), String::new(), false);
    let mut chars = line.chars().peekable();
    while let Some(c) = chars.next() {
        match c {
            '"' if quoted && chars.peek() == Some(&'"') => {
                cur.push('"');
                chars.next();
            }
            '"' => quoted = !quoted,
            ',' if !quoted => out.push(std::mem::take(&mut cur)),
            _ => cur.push(c),
        }
    }
    out.push(cur);
    out
}

/// (stage, skill, episode) -> (success, slot) of a run's `episodes.csv`.
fn episodes(run: &Path) -> BTreeMap<(usize, String, usize), (bool, Option<usize>)> {
    let text = std::fs::read_to_string(run.join("episodes.csv")).unwrap_or_else(|e| panic!("{}: {e}", run.display()));
    let mut lines = text.lines();
    let head = fields(lines.next().expect("a header"));
    let col = |n: &str| head.iter().position(|h| h == n).unwrap_or_else(|| panic!("no column {n}"));
    let (st, sk, ep, ok, sl) = (col("stage"), col("skill"), col("episode"), col("success"), col("slot"));
    let mut out = BTreeMap::new();
    for l in lines {
        let f = fields(l);
        let key = (f[st].parse().unwrap(), f[sk].clone(), f[ep].parse().unwrap());
        out.insert(key, (f[ok] == "1", f[sl].parse().ok()));
    }
    out
}

#[derive(Default, Clone, Copy)]
struct Tally {
    episodes: usize,
    ours: usize,
    reference: usize,
}

impl Tally {
    fn add(&mut self, ours: bool, reference: bool) {
        self.episodes += 1;
        self.ours += ours as usize;
        self.reference += reference as usize;
    }
    fn row(&self) -> String {
        let pct = |k: usize| 100.0 * k as f64 / self.episodes.max(1) as f64;
        format!(
            "{} | {:.1} | {:.1} | {:+.1}",
            self.episodes,
            pct(self.ours),
            pct(self.reference),
            pct(self.ours) - pct(self.reference)
        )
    }
}

fn bin(demos: usize) -> &'static str {
    match demos {
        0 => "0 (a slot no demonstration of the skill reaches)",
        1 => "1",
        2..=3 => "2-3",
        4..=7 => "4-7",
        _ => "8 or more",
    }
}

fn main() {
    let pairs: Vec<(String, String)> = std::env::args()
        .skip(1)
        .map(|a| {
            let (x, y) = a.split_once('=').expect("arguments: NBAGENT_RUN=REFERENCE_RUN");
            (x.to_string(), y.to_string())
        })
        .collect();
    assert!(!pairs.is_empty(), "arguments: NBAGENT_RUN=REFERENCE_RUN ...");
    let sim = SimConfig::default_preset();
    let cache = nbagent::lang::cache_dir(None);
    let mut by_bin: BTreeMap<&'static str, Tally> = BTreeMap::new();
    let mut by_skill: BTreeMap<String, (Tally, Vec<usize>)> = BTreeMap::new();
    let mut by_skill_bin: BTreeMap<(String, &'static str), Tally> = BTreeMap::new();
    for (ours, reference) in &pairs {
        let (ours, reference) = (Path::new(ours), Path::new(reference));
        let text = std::fs::read_to_string(ours.join("setting.json")).expect("a run directory");
        let setting =
            nbagent::strategy::stored_setting(&text, &nbagent::config::Source(ours.join("setting.json"))).unwrap();
        let enc = TextEncoder::load(&cache, setting.model_config().unwrap().lang_len).unwrap();
        let train = training_instructions(&setting, &sim, &enc).unwrap();
        let (a, b) = (episodes(ours), episodes(reference));
        for (m, st) in setting.stages.iter().enumerate() {
            let ck = checkpoint::stage_dir(ours, m, st.iterations);
            let state = checkpoint::read_state(&ck).unwrap_or_else(|e| panic!("{e:#}"));
            let bank = state.bank.unwrap_or_else(|| panic!("{}: no skill bank (not an NBAgent run?)", ck.display()));
            for skill in &st.skills {
                // the skill's demonstrations per slot, through the bank the stage ended with
                let mut demos: BTreeMap<usize, usize> = BTreeMap::new();
                for (_, it) in train.iter().filter(|(_, it)| &it.skill == skill) {
                    if let Some(r) = bank.route(&it.sentence) {
                        *demos.entry(r.code).or_default() += 1;
                    }
                }
                let entry = by_skill.entry(skill.clone()).or_default();
                entry.1.push(demos.len());
                for ((stage, sk, e), (ok, slot)) in
                    a.range((m + 1, skill.clone(), 0)..(m + 1, skill.clone(), usize::MAX))
                {
                    let Some(&(ref_ok, _)) = b.get(&(*stage, sk.clone(), *e)) else {
                        panic!("{}: no episode {e} of {sk} after stage {stage}", reference.display())
                    };
                    let n = slot.and_then(|h| demos.get(&h).copied()).unwrap_or(0);
                    by_bin.entry(bin(n)).or_default().add(*ok, ref_ok);
                    entry.0.add(*ok, ref_ok);
                    by_skill_bin.entry((skill.clone(), bin(n))).or_default().add(*ok, ref_ok);
                }
            }
        }
    }
    println!("{} run pair(s); each skill's test episodes right after the stage that learned it\n", pairs.len());
    println!("| demonstrations of the skill in the episode's slot | test episodes | NBAgent success % | reference % on the same scenes | difference |");
    println!("|---|---|---|---|---|");
    for (k, t) in &by_bin {
        println!("| {k} | {} |", t.row());
    }
    println!(
        "\n| skill | slots its demonstrations reach (per run) | test episodes | NBAgent % | reference % | difference |"
    );
    println!("|---|---|---|---|---|---|");
    for (s, (t, slots)) in &by_skill {
        let slots: Vec<String> = slots.iter().map(|n| n.to_string()).collect();
        println!("| {s} | {} | {} |", slots.join(", "), t.row());
    }
    println!("\n| skill | demonstrations in the slot | test episodes | NBAgent % | reference % | difference |");
    println!("|---|---|---|---|---|---|");
    for ((s, k), t) in &by_skill_bin {
        println!("| {s} | {k} | {} |", t.row());
    }
}
