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

#[cfg(test)]
mod tests {
    use super::*;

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
