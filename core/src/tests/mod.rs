//! Unit tests of the graph language and the executor, on tiny test node
//! types that count, sleep, fail and meet at rendezvous points.

mod executor;
mod graph;
pub(crate) mod kit;
mod shard;
