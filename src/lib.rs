//! mcl-dlf: coarse-to-fine 3D LiDAR localization (MCL-DLF) as a library.
pub mod cloud;
pub mod dataset;
pub mod geometry;
pub mod net;
pub mod register;
