//! mcl-dlf: coarse-to-fine 3D LiDAR localization (MCL-DLF) as a library.
//!
//! Layers, bottom up (a module uses only the ones above it in this list): `geometry` → `cloud` → `dataset`,
//! `sim` → `sparse` → `net` → `mcl`, `train` → `localizer` → `service` (the daemon; nothing imports it).
pub mod cloud;
pub mod dataset;
pub mod eval;
pub mod geometry;
pub mod linalg;
pub mod localizer;
pub mod map;
pub mod mcl;
pub mod net;
pub mod register;
pub mod service;
pub mod sim;
pub mod sparse;
pub mod train;
