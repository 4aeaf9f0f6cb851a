//! How far a checkpoint's latents moved from where they started: for PerAct's shared `latents`
//! and for each SEP slot's `sep.latents.{h}` in use, the rms of (trained - initial) against the
//! rms of the initial array, and how far each slot is from the others (their starting arrays are
//! independent draws unless `[sep] latent_init = "shared"`). The initial arrays are rebuilt from
//! the run's seed (`setting.json` two folders up) as `nbagent train` draws them.
//!
//!     cargo run --release --example latent_drift -- <checkpoint dir>
use nbagent::model::policy::Policy;
use nbagent::train::checkpoint;
use std::path::Path;

fn values(p: &Policy, name: &str) -> Option<Vec<f32>> {
    let vars = p.vars();
    let v = &vars.iter().find(|(n, _)| n == name)?.1;
    Some(v.as_tensor().flatten_all().unwrap().to_vec1().unwrap())
}

fn rms(v: &[f32]) -> f64 {
    (v.iter().map(|&x| (x as f64) * (x as f64)).sum::<f64>() / v.len() as f64).sqrt()
}

fn diff(a: &[f32], b: &[f32]) -> Vec<f32> {
    a.iter().zip(b).map(|(x, y)| x - y).collect()
}

fn main() {
    let dir = std::env::args().nth(1).expect("usage: latent_drift <checkpoint dir>");
    let dir = Path::new(&dir);
    let (trained, st) = checkpoint::open_policy(dir).unwrap();
    let setting = dir.parent().and_then(Path::parent).map(|r| r.join("setting.json")).unwrap();
    let text = std::fs::read_to_string(&setting).unwrap_or_else(|e| panic!("{}: {e}", setting.display()));
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let seed = v["seed"].as_u64().expect("setting.json: seed");
    let shared = v.pointer("/sep/latent_init").and_then(|x| x.as_str()) == Some("shared");
    let init = Policy::new(&st.model, st.kind(), seed).unwrap();
    if shared {
        init.share_latent_init(seed).unwrap();
    }
    println!("{}: seed {seed}, stage {} iteration {}", dir.display(), st.stage, st.iteration);
    if let (Some(t), Some(i)) = (values(&trained, "latents"), values(&init, "latents")) {
        println!("latents (shared): start rms {:.4}, moved rms {:.4}", rms(&i), rms(&diff(&t, &i)));
    }
    let Some(bank) = &trained.bank else { return };
    let slots: Vec<Vec<f32>> =
        (0..bank.in_use()).map(|h| values(&trained, &format!("sep.latents.{h}")).unwrap()).collect();
    let mut moved = Vec::new();
    for (h, t) in slots.iter().enumerate() {
        let i = values(&init, &format!("sep.latents.{h}")).unwrap();
        moved.push(rms(&diff(t, &i)));
        println!(
            "sep.latents.{h} (opened in stage {}): start rms {:.4}, moved rms {:.4}",
            bank.opened[h] + 1,
            rms(&i),
            moved[h]
        );
    }
    let mut apart = Vec::new();
    for a in 0..slots.len() {
        for b in a + 1..slots.len() {
            apart.push(rms(&diff(&slots[a], &slots[b])));
        }
    }
    if !apart.is_empty() {
        apart.sort_by(f64::total_cmp);
        moved.sort_by(f64::total_cmp);
        println!(
            "{} slots: moved rms median {:.4} (max {:.4}); between two slots rms median {:.4} (min {:.4})",
            slots.len(),
            moved[moved.len() / 2],
            moved[moved.len() - 1],
            apart[apart.len() / 2],
            apart[0]
        );
    }
}
