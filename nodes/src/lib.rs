//! mvsflow-nodes: every built-in node, grouped by concern.

pub mod fusion;
pub mod io;
pub mod scene;
