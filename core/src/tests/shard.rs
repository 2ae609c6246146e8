//! Scale-out on the test nodes: shards store the gather inputs of their
//! items only, a gather run runs the gather nodes only, and the result
//! equals the single run's; what cannot be stored or gathered is refused.

use std::sync::Arc;

use super::kit::{NUM, Num, recorded, registry, write_files};
use crate::codec::{CodecError, Decoder, Encoder, PortCodec};
use crate::executor::{self, ExecOptions};
use crate::graph::{self, Graph};
use crate::registry::Registry;
use crate::shard::Shard;
use crate::value::{PortType, Value};

struct NumCodec;
impl PortCodec for NumCodec {
    fn port_type(&self) -> PortType {
        NUM
    }
    fn encode(&self, value: &Value, enc: &mut Encoder) -> Result<(), CodecError> {
        let n = value.downcast_ref::<Num>().ok_or("not a Num")?;
        enc.f64(n.x);
        enc.bytes(&n.payload);
        Ok(())
    }
    fn decode(&self, dec: &mut Decoder) -> Result<Value, CodecError> {
        Ok(Value::new(Num {
            x: dec.f64()?,
            payload: dec.bytes()?.to_vec(),
        }))
    }
}

fn with_codec() -> Registry {
    let mut r = registry();
    r.register_codec(Arc::new(NumCodec));
    r
}

fn graph_text(tag: &str, items: usize, extra: &str) -> String {
    format!(
        r#"
[nodes.src]
type = "test.source"
items = {items}
tag = "{tag}"
[nodes.a]
type = "test.map"
inputs = {{ x = "src.n" }}
tag = "{tag}"
{extra}
[nodes.w]
type = "test.write"
inputs = {{ x = "a.y" }}
[nodes.sum]
type = "test.gather"
inputs = {{ x = "a.y" }}
tag = "{tag}"
[nodes.total]
type = "test.write"
inputs = {{ x = "sum.sum" }}
dir = "total"
"#
    )
}

fn load(dir: &std::path::Path, text: &str) -> Graph {
    std::fs::write(dir.join("main.toml"), text).unwrap();
    let loaded = graph::load(&dir.join("main.toml"), &[], &registry());
    loaded
        .graph
        .unwrap_or_else(|| panic!("{}", loaded.diagnostics.render(&loaded.sources, false)))
}

fn opts(out: &std::path::Path) -> ExecOptions {
    let mut o = ExecOptions::new(out);
    o.progress = false;
    o.threads = 2;
    o
}

fn shard(i: usize, n: usize) -> Shard {
    Shard { index: i, count: n }
}

#[test]
fn three_shards_and_a_gather_equal_the_single_run() {
    let dir = write_files(&[]);
    let g = load(dir.path(), &graph_text("sh3", 7, ""));
    let reg = with_codec();
    let single = dir.path().join("single");
    executor::run(&g, &opts(&single)).expect("single run");
    let out = dir.path().join("multi");
    for i in 0..3 {
        let r = executor::run_shard(&g, &opts(&out), shard(i, 3), &reg).expect("shard");
        assert_eq!(r.items, [3, 2, 2][i], "items of shard {i}/3");
    }
    // The shards loaded every item once, and nothing was gathered yet.
    let ev = recorded("sh3");
    let loads = ev.iter().filter(|e| e.starts_with("load")).count();
    assert_eq!(
        loads,
        7 * 2,
        "single run + shards each load every item once"
    );
    let gathers_before = ev.iter().filter(|e| e.starts_with("gather")).count();
    assert_eq!(gathers_before, 7, "only the single run gathered");
    assert!(!out.join("total").exists(), "shards run no gather");
    for k in 0..7 {
        assert!(out.join(format!("values/{k:04}.txt")).exists());
    }
    let r = executor::run_gather(&g, &opts(&out), &reg).expect("gather");
    assert_eq!(r.items, 7);
    let ev = recorded("sh3");
    assert_eq!(
        ev.iter().filter(|e| e.starts_with("load")).count(),
        14,
        "the gather run loads no item"
    );
    assert_eq!(ev.iter().filter(|e| e.starts_with("gather")).count(), 14);
    let read = |d: &std::path::Path| std::fs::read_to_string(d.join("total/scene.txt")).unwrap();
    assert_eq!(read(&single), read(&out));
    assert_eq!(read(&out).trim(), "28", "sum of (k + 1) for k in 0..7");
}

#[test]
fn a_port_type_without_codec_cannot_be_sharded() {
    let dir = write_files(&[]);
    let g = load(dir.path(), &graph_text("nocodec", 2, ""));
    let out = dir.path().join("out");
    let e = executor::run_shard(&g, &opts(&out), shard(0, 2), &registry())
        .expect_err("Num has no codec here")
        .error
        .to_string();
    assert!(
        e.contains(
            "gather node `sum` input `x` receives `Num` (from `a.y`), a port type that cannot be stored"
        ),
        "{e}"
    );
    assert!(recorded("nocodec").is_empty(), "nothing ran: {e}");
}

#[test]
fn a_failed_shard_leaves_no_manifest_and_the_gather_names_it() {
    let dir = write_files(&[]);
    let reg = with_codec();
    let out = dir.path().join("out");
    let good = load(dir.path(), &graph_text("failed", 4, ""));
    // A first, complete run of shard 1/2 ...
    executor::run_shard(&good, &opts(&out), shard(1, 2), &reg).expect("shard 1");
    executor::run_shard(&good, &opts(&out), shard(0, 2), &reg).expect("shard 0");
    // ... then a rerun of it that fails on item 3: its old manifest is gone.
    let bad = load(dir.path(), &graph_text("failed", 4, "fail_on = 3"));
    let f = executor::run_shard(&bad, &opts(&out), shard(1, 2), &reg).expect_err("fails");
    assert!(
        f.error.to_string().contains("refusing item 3"),
        "{}",
        f.error
    );
    assert!(!out.join("shards/shard-1-of-2/manifest.json").exists());
    let e = executor::run_gather(&good, &opts(&out), &reg)
        .expect_err("shard 1 is incomplete")
        .error
        .to_string();
    assert!(e.contains("missing shard 1/2 of 2"), "{e}");
    assert!(
        e.contains("incomplete (still running or failed): 1/2"),
        "{e}"
    );
    assert!(!out.join("total").exists());
}

#[test]
fn shards_of_another_graph_are_refused() {
    let dir = write_files(&[]);
    let reg = with_codec();
    let out = dir.path().join("out");
    let g = load(dir.path(), &graph_text("other", 4, ""));
    for i in 0..2 {
        executor::run_shard(&g, &opts(&out), shard(i, 2), &reg).expect("shard");
    }
    let changed = load(dir.path(), &graph_text("other", 4, "add = 2.0"));
    let e = executor::run_gather(&changed, &opts(&out), &reg)
        .expect_err("parameters changed")
        .error
        .to_string();
    assert!(
        e.contains("with other nodes, parameters or `--set` values"),
        "{e}"
    );
}
