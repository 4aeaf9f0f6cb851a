//! Demonstrations to training data: recording expert episodes, keyframe discovery and episode
//! files (training pairs, augmentation and the replay memory come next).

pub mod augment;
pub mod episode;
pub mod keyframes;
pub mod pairs;
pub mod record;

pub use episode::{DataError, Episode, Frames, FORMAT_VERSION};
pub use keyframes::{discover, GripperState};
pub use pairs::{training_pairs, Pair};
