//! PerAct's keyframe rule (reference notes section 3), adapted to the floating gripper: the
//! "joint velocities" it tests are the palm's twist and the fingers' speed.
//!
//! ```text
//! stopped(i) = buf <= 0 && still(i) && i < N-2 && g[i] == g[i+1] == g[i-1] == g[i-2]
//! buf = stopped ? 4 : buf - 1            (buf starts at 0)
//! keyframe i  iff  i != 0 && (g[i] != g[i-1] || i == N-1 || stopped(i))
//! then: if the last two keyframes are adjacent, drop the second-to-last
//! ```
//! `g` is RLBench's `gripper_open`: 1 when the fingers are more than 95% open.

use crate::sim::{Pose, Rotation, Vector};

/// The gripper at one recorded physics step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GripperState {
    pub position: Vector,
    pub rotation: Rotation,
    /// Finger opening as a fraction of its travel, 0..1.
    pub open_amount: f32,
    /// The `ignore_collisions` flag of the action being executed.
    pub ignore_collisions: bool,
}

impl GripperState {
    pub fn gripper_open(&self) -> bool {
        self.open_amount > 0.95
    }
    pub fn pose(&self) -> Pose {
        Pose::from_parts(self.position, self.rotation)
    }
}

/// Thresholds of "at rest" between two steps `dt` apart.
const STILL_LINEAR: f32 = 1e-3; // m/s
const STILL_ANGULAR: f32 = 1e-2; // rad/s
const STILL_FINGERS: f32 = 1e-3; // travel fraction per second
const BUFFER: i32 = 4;

fn still(prev: &GripperState, cur: &GripperState, dt: f32) -> bool {
    (cur.position - prev.position).length() / dt < STILL_LINEAR
        && cur.rotation.angle_between(prev.rotation) / dt < STILL_ANGULAR
        && (cur.open_amount - prev.open_amount).abs() / dt < STILL_FINGERS
}

/// Indices of the keyframes of an episode recorded every physics step.
pub fn discover(states: &[GripperState], dt: f32) -> Vec<usize> {
    let n = states.len();
    let g: Vec<bool> = states.iter().map(GripperState::gripper_open).collect();
    let mut keys = Vec::new();
    let mut buf: i32 = 0;
    for i in 0..n {
        // Python's negative indices wrap at i = 0, 1; a still test needs a previous step
        let at = |k: isize| g[k.rem_euclid(n as isize) as usize];
        let ii = i as isize;
        let stopped = buf <= 0
            && i > 0
            && still(&states[i - 1], &states[i], dt)
            && i + 2 < n
            && g[i] == g[i + 1]
            && g[i] == at(ii - 1)
            && at(ii - 2) == at(ii - 1);
        buf = if stopped { BUFFER } else { buf - 1 };
        if i != 0 && (g[i] != g[i - 1] || i == n - 1 || stopped) {
            keys.push(i);
        }
    }
    if keys.len() >= 2 && keys[keys.len() - 1] == keys[keys.len() - 2] + 1 {
        keys.remove(keys.len() - 2);
    }
    keys
}

/// A keyframe that moves the gripper by at most this much from the keyframe before it (the first:
/// from the episode's start), and leaves the fingers' open state as it was, is a **rest**: the
/// executor paused, or the fingers finished closing (issue 28; `diagnostics/keyframe_rests.rs`).
pub const REST_DISTANCE: f32 = 0.005; // m
pub const REST_ANGLE_DEG: f32 = 2.0;

/// Is keyframe state `cur` a rest after `prev` (the previous keyframe's state)?
pub fn is_rest(prev: &GripperState, cur: &GripperState) -> bool {
    let moved = (cur.position - prev.position).length() > REST_DISTANCE
        || cur.rotation.angle_between(prev.rotation) > REST_ANGLE_DEG.to_radians();
    !moved && cur.gripper_open() == prev.gripper_open()
}

/// `keyframes` less its rests, each compared with the keyframe before it in the full list (a
/// run of rests after a move are all rests); the full list if every keyframe were a rest.
pub fn without_rests(states: &[GripperState], keyframes: &[usize]) -> Vec<usize> {
    let Some(first) = states.first() else { return keyframes.to_vec() };
    let mut prev = *first;
    let mut kept = Vec::with_capacity(keyframes.len());
    for &k in keyframes {
        let cur = states[k];
        if !is_rest(&prev, &cur) {
            kept.push(k);
        }
        prev = cur;
    }
    if kept.is_empty() {
        keyframes.to_vec()
    } else {
        kept
    }
}

pub use crate::config::setting::KeyframeRule;

/// The keyframes of an episode's `states` that `rule` keeps (`[train] keyframes`).
pub fn kept(rule: KeyframeRule, states: &[GripperState], keyframes: &[usize]) -> Vec<usize> {
    match rule {
        KeyframeRule::All => keyframes.to_vec(),
        KeyframeRule::NoRests => without_rests(states, keyframes),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A move, a rest at the same pose, a grasp in place, a rest after it, a final move: the
    /// rests go, the grasp in place stays.
    #[test]
    fn rests_are_the_keyframes_that_change_nothing() {
        let s = vec![
            state(0.0, 1.0),
            state(0.05, 1.0),  // 1: a move
            state(0.052, 1.0), // 2: a rest (2 mm)
            state(0.052, 0.0), // 3: a grasp in place
            state(0.052, 0.0), // 4: a rest
            state(0.2, 0.0),   // 5: a move
        ];
        let keys = [1, 2, 3, 4, 5];
        assert_eq!(without_rests(&s, &keys), vec![1, 3, 5]);
        assert_eq!(kept(KeyframeRule::All, &s, &keys), keys.to_vec());
        assert_eq!(kept(KeyframeRule::NoRests, &s, &keys), vec![1, 3, 5]);
        // nothing but rests: the list as it was
        assert_eq!(without_rests(&s[..1].repeat(3), &[1, 2]), vec![1, 2]);
    }

    fn state(x: f32, open: f32) -> GripperState {
        GripperState {
            position: Vector::new(x, 0.0, 1.0),
            rotation: Rotation::IDENTITY,
            open_amount: open,
            ignore_collisions: false,
        }
    }

    #[test]
    fn stops_and_gripper_changes_are_keyframes() {
        let dt = 0.01;
        let mut s = Vec::new();
        // move, rest 4 steps, close (fingers moving), rest 4, move, rest to the end
        for k in 0..10 {
            s.push(state(k as f32 * 0.01, 1.0));
        }
        for _ in 0..4 {
            s.push(state(0.09, 1.0));
        }
        for k in 1..=5 {
            s.push(state(0.09, 1.0 - k as f32 * 0.2));
        }
        for _ in 0..4 {
            s.push(state(0.09, 0.0));
        }
        for k in 1..=10 {
            s.push(state(0.09 + k as f32 * 0.01, 0.0));
        }
        for _ in 0..3 {
            s.push(state(0.19, 0.0));
        }
        let keys = discover(&s, dt);
        // worked by hand: the first rest step after the move (10, buffer set to 4), the first
        // closing step (14: open 0.8 < 0.95), the first still step once the fingers stopped
        // (19), the first rest step after the second move (33), the last step (35)
        assert_eq!(keys, vec![10, 14, 19, 33, 35]);
    }

    #[test]
    fn keyframes_drop_adjacent_last() {
        let dt = 0.01;
        // moving until one step before the end, then at rest: the stop and the last step are
        // adjacent, and PerAct keeps only the last
        let mut s: Vec<_> = (0..20).map(|k| state(k as f32 * 0.01, 1.0)).collect();
        s.push(state(0.19, 1.0));
        s.push(state(0.19, 1.0));
        s.push(state(0.19, 1.0));
        let keys = discover(&s, dt);
        assert_eq!(keys.last(), Some(&(s.len() - 1)));
        assert!(keys.windows(2).all(|w| w[1] > w[0] + 1), "{keys:?}");
    }
}
