//! Integration tests: one binary (every file directly in tests/ would be a
//! separate binary linking everything), one module per concern.

mod bad_input;
mod cli;
mod colmap;
mod common;
mod crash;
mod eval;
mod fuzz;
mod graphs;
mod network;
mod plugins;
mod readme;
mod report;
mod scenes;
mod shard;
mod slurm;
mod train;
