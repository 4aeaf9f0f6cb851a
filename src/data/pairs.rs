//! Training pairs as PerAct makes them (`fill_replay` / `_add_keypoints_to_replay`, reference
//! notes section 3): from every start frame (each `START_EVERY` steps) a chain of pairs
//! (observation at the start frame or the previous keyframe -> next keyframe's action).
//! Keyframes at or before the start are skipped; the pairs of later chains repeat the
//! keyframe-to-keyframe ones, as PerAct's replay does.

use super::episode::{Episode, START_EVERY};
use crate::sim::KeyframeAction;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pair {
    /// Step of the observation (a recorded frame).
    pub obs_step: usize,
    /// Step of the target keyframe.
    pub keyframe: usize,
    /// The gripper's opening at the observation (a fraction of its widest) and the pair's place
    /// in its chain (the action index PerAct's proprio normalises, `model::input::proprio`).
    pub open_amount: f32,
    pub t: usize,
    /// The target: keyframe k's pose and gripper, `ignore_collisions` of step k - 1.
    pub action: KeyframeAction,
}

pub fn training_pairs(ep: &Episode) -> Vec<Pair> {
    training_pairs_of(ep, &ep.keyframes)
}

/// [`training_pairs`] over a subset of the episode's keyframes (`KeyframeRule::apply`).
pub fn training_pairs_of(ep: &Episode, keyframes: &[usize]) -> Vec<Pair> {
    let n = ep.states.len();
    let mut out = Vec::new();
    for start in (0..n).step_by(START_EVERY) {
        let chain: Vec<usize> = keyframes.iter().copied().filter(|&k| k > start).collect();
        let mut obs = start;
        for (t, &k) in chain.iter().enumerate() {
            let s = &ep.states[obs];
            let target = &ep.states[k];
            out.push(Pair {
                obs_step: obs,
                keyframe: k,
                open_amount: s.open_amount,
                t,
                action: KeyframeAction::new(
                    target.position,
                    target.rotation,
                    target.gripper_open(),
                    ep.states[k.saturating_sub(1)].ignore_collisions,
                ),
            });
            obs = k;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SimConfig;
    use crate::sim::tasks;

    #[test]
    fn pairs_follow_peract_chains() {
        let cfg = SimConfig::default_preset();
        let spec = tasks::lookup("open_drawer").unwrap();
        let (ep, _) = crate::data::record::record_expert(spec, &cfg, 1, 2, false).unwrap();
        let pairs = training_pairs(&ep);
        let k = &ep.keyframes;
        // the first chain starts at frame 0 and walks every keyframe
        assert_eq!(pairs[0].obs_step, 0);
        assert_eq!(pairs[0].keyframe, k[0]);
        for (j, p) in pairs[..k.len()].iter().enumerate() {
            assert_eq!(p.keyframe, k[j]);
            assert_eq!(p.obs_step, if j == 0 { 0 } else { k[j - 1] });
            assert_eq!(p.t, j);
            let open = if j == 0 { ep.states[0].open_amount } else { ep.states[k[j - 1]].open_amount };
            assert_eq!(p.open_amount, open);
        }
        // every observation is a recorded frame, every target a keyframe
        for p in &pairs {
            assert!(ep.frames.steps.binary_search(&p.obs_step).is_ok());
            assert!(k.contains(&p.keyframe) && p.keyframe > p.obs_step);
        }
        // chains from later start frames skip keyframes at or before their start
        let second: Vec<_> = pairs.iter().filter(|p| p.obs_step == START_EVERY).collect();
        if let Some(p) = second.first() {
            assert_eq!(p.keyframe, *k.iter().find(|&&x| x > START_EVERY).unwrap());
        }
    }
}
