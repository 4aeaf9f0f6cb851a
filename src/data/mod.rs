//! Demonstrations to training data: recording expert episodes, keyframe discovery, episode
//! files, PerAct's training pairs, SE(3) augmentation and the replay memory.

pub mod augment;
pub mod episode;
pub mod keyframes;
pub mod memory;
pub mod pairs;
pub mod record;

pub use episode::{DataError, Episode, Frames, FORMAT_VERSION};
pub use keyframes::KeyframeRule;
pub use keyframes::{discover, GripperState};
pub use pairs::{training_pairs, training_pairs_of, Pair};
