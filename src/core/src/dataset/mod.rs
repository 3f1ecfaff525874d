//! Stereo datasets on disk: the layouts (US3D track-2, WHU-Stereo, plain folders, SceneFlow),
//! listing their pairs, loading them, and training-time augmentation.

pub mod augment;
pub(crate) mod folder;
pub mod format;
pub mod list;
pub mod pairs;
pub mod sample;
pub(crate) mod sceneflow;
pub(crate) mod us3d;
pub(crate) mod whu;

pub use augment::{center_crop, random_crop, PhotometricAug};
pub use format::{detect_format, Format};
pub use list::list_pairs;
pub use pairs::PairPaths;
pub use sample::{load_sample, StereoSample};
