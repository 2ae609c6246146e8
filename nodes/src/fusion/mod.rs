//! Nodes that turn depth maps into point clouds.

pub mod backproject;
