//! What several benches share: the tabletop scene (table, gripper and 20 objects) as the front
//! camera sees it.

use nbagent::config::SimConfig;
use nbagent::sim::{scene, CameraRig, Frame, Renderer, World};

/// The front camera's world points and RGB of the tabletop scene (seed 0).
pub fn front_cloud() -> (Vec<[f32; 3]>, Vec<u8>) {
    let cfg = SimConfig::default_preset();
    let mut world = World::new(&cfg);
    let spec = scene::lookup("tabletop").expect("tabletop scene");
    spec.build_into(&mut world, &mut nbagent::util::rng_for(0, "bench"), 0, 60).expect("builds");
    let rig = CameraRig::from_config(&cfg.cameras);
    let mut frame = Frame::new(cfg.cameras.width, cfg.cameras.height);
    Renderer::new().render(&world, &rig.front, &mut frame);
    (rig.front.world_points(&frame), frame.rgb.clone())
}
