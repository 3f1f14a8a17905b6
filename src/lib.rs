//! mcl-dlf: coarse-to-fine 3D LiDAR localization (MCL-DLF) as a library.
//!
//! Layers, bottom up (a module uses only the ones before it; docs/ARCHITECTURE.md has the same list):
//! `geometry`, `linalg` → `cloud` → `dataset`, `sim` → `sparse` → `net` → `train` → `mcl` → `map` → `register`
//! → `localizer` → `eval` → `service` (the daemon). Nothing in the library imports `eval` or `service`.
//! `plot` (fonts and styles of every PNG) and `errors` (how errors are worded) stand beside them all.
pub mod cloud;
pub mod dataset;
pub mod errors;
pub mod eval;
pub mod geometry;
pub mod linalg;
pub mod localizer;
pub mod map;
pub mod mcl;
pub mod net;
pub mod plot;
pub mod register;
pub mod service;
pub mod sim;
pub mod sparse;
pub mod train;
