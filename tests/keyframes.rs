//! PerAct's keyframe rule on the experts' own episodes: every expert waypoint comes back as a
//! keyframe with the waypoint's pose and gripper state, and without the rests
//! (`[train] keyframes = "no-rests"`) every waypoint that moves the gripper or its fingers still
//! does.

use nbagent::config::SimConfig;
use nbagent::data::keyframes::{without_rests, REST_ANGLE_DEG, REST_DISTANCE};
use nbagent::data::{discover, GripperState};
use nbagent::sim::gripper::MAX_OPENING;
use nbagent::sim::tasks;

#[test]
fn keyframes_recover_every_expert_waypoint() {
    let cfg = SimConfig::default_preset();
    for spec in tasks::ALL {
        let mut ep = spec.episode(&cfg, 0, 0).unwrap();
        let actions = ep.task.expert(&ep.world);
        let mut states = Vec::new();
        let mut action_of_step = Vec::new();
        let r = ep.run_actions(&actions, false, &mut |w, a| {
            let p = w.gripper.pose(&w.physics);
            states.push(GripperState {
                position: p.translation,
                rotation: p.rotation,
                open_amount: w.gripper.opening / MAX_OPENING,
                ignore_collisions: a.ignore_collisions,
            });
            action_of_step.push(actions.iter().position(|x| std::ptr::eq(x, a)).unwrap());
        });
        assert!(r.success, "{}: expert failed", spec.name);
        let keys = discover(&states, cfg.physics.dt);
        let kept = without_rests(&states, &keys);
        let mut before = (states[0].position, states[0].rotation, states[0].gripper_open());
        for (k, a) in actions.iter().enumerate() {
            let moves = (a.position - before.0).length() > 2.0 * REST_DISTANCE
                || a.rotation.angle_between(before.1) > 2.0 * REST_ANGLE_DEG.to_radians()
                || a.gripper_open != before.2;
            before = (a.position, a.rotation, a.gripper_open);
            let found_in = |list: &[usize]| {
                list.iter().any(|&j| {
                    let s = &states[j];
                    // the keyframe may sit at the start of the next action's window (the last
                    // step of this one is at rest only once the gripper has finished)
                    let window = action_of_step[j] == k || (j > 0 && action_of_step[j - 1] == k);
                    window
                        && (s.position - a.position).length() < 1e-3
                        && s.rotation.angle_between(a.rotation) < 1f32.to_radians()
                        && s.gripper_open() == a.gripper_open
                })
            };
            if moves {
                assert!(
                    found_in(&kept),
                    "{}: moving waypoint {k} lost with the rests: {kept:?} of {keys:?}",
                    spec.name
                );
            }
            assert!(
                found_in(&keys),
                "{}: waypoint {k} of {} ({a:?}) not among keyframes {keys:?}",
                spec.name,
                actions.len()
            );
        }
        assert!(
            keys.len() <= 3 * actions.len(),
            "{}: {} keyframes for {} waypoints",
            spec.name,
            keys.len(),
            actions.len()
        );
    }
}
