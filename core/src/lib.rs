//! objloc-core: the pure heart of objloc — object model, readers, extraction,
//! codecs and registration. No async runtime, transport, storage or ONNX
//! Runtime here (`cargo tree -p objloc-core` shows it).

pub mod class;
pub mod codec;
pub mod coverage;
pub mod dbscan;
pub mod extract;
pub mod geo;
pub mod io;
pub mod keyframe;
pub mod landmark;
pub mod object;

pub use class::{Class, ClassFilter, LABEL_SET_VERSION};
pub use object::{Object, ObjectSet, Pose};
pub mod degrade;
pub mod fixtures;
pub mod hash;
pub mod metrics;
pub mod registration;
pub mod world_change;
