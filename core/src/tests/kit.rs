//! Test node types. State shared between a test and its nodes is keyed by
//! a `tag` parameter, since tests run in parallel in one process.

use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Condvar, Mutex, OnceLock};
use std::time::Duration;

use crate::node::*;
use crate::param::{Params, PathKind};
use crate::registry::Registry;
use crate::value::{PortType, PortValue};

pub const NUM: PortType = PortType("Num");
pub const TEXT: PortType = PortType("Text");

#[derive(Debug, Clone)]
pub struct Num {
    pub x: f64,
    pub payload: Vec<u8>,
}
impl PortValue for Num {
    fn port_type(&self) -> PortType {
        NUM
    }
    fn bytes(&self) -> usize {
        self.payload.len() + 8
    }
}

fn events() -> &'static Mutex<HashMap<String, Vec<String>>> {
    static E: OnceLock<Mutex<HashMap<String, Vec<String>>>> = OnceLock::new();
    E.get_or_init(Default::default)
}
pub fn record(tag: &str, event: String) {
    events()
        .lock()
        .unwrap()
        .entry(tag.into())
        .or_default()
        .push(event);
}
pub fn recorded(tag: &str) -> Vec<String> {
    events()
        .lock()
        .unwrap()
        .get(tag)
        .cloned()
        .unwrap_or_default()
}

/// Wait until `n` callers with this tag have arrived; false on timeout.
fn rendezvous(tag: &str, n: usize, timeout: Duration) -> bool {
    static R: OnceLock<(Mutex<HashMap<String, usize>>, Condvar)> = OnceLock::new();
    let (m, cv) = R.get_or_init(Default::default);
    let mut g = m.lock().unwrap();
    *g.entry(tag.into()).or_default() += 1;
    cv.notify_all();
    let (g, res) = cv.wait_timeout_while(g, timeout, |g| g[tag] < n).unwrap();
    drop(g);
    !res.timed_out()
}

struct Source {
    items: Vec<ItemKey>,
    bytes: usize,
    tag: String,
}
impl SourceNode for Source {
    fn items(&self) -> &[ItemKey] {
        &self.items
    }
    fn load(&self, _ctx: &RunCtx, item: &ItemKey) -> Result<Outputs, NodeError> {
        record(&self.tag, format!("load {}", item.index));
        Ok(Outputs::new().with_named(
            "n",
            Num {
                x: item.index as f64,
                payload: vec![0; self.bytes],
            },
        ))
    }
}

struct SourceF;
impl NodeFactory for SourceF {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new("test.source", NodeKind::Source, "emits items 0..n")
            .param(ParamSpec::int("items", 3, "item count").range(0.0, 1000.0))
            .param(ParamSpec::int("bytes", 0, "payload bytes per item").range(0.0, 1e9))
            .param(ParamSpec::string("tag", "", "event log key"))
            .output(PortSpec::new("n", NUM, "the item index"))
    }
    fn build(&self, p: &Params, _: &BuildCtx) -> Result<NodeImpl, NodeError> {
        let items = (0..p.usize("items")?)
            .map(|i| ItemKey::new(i, format!("{i:04}")))
            .collect();
        Ok(NodeImpl::Source(Box::new(Source {
            items,
            bytes: p.usize("bytes")?,
            tag: p.str("tag")?.into(),
        })))
    }
}

struct Map {
    add: f64,
    sleep_ms: u64,
    fail_on: i64,
    panic_on: i64,
    meet: usize,
    tag: String,
}
impl MapNode for Map {
    fn run(&self, ctx: &RunCtx, inputs: &Inputs) -> Result<Outputs, NodeError> {
        let x = inputs.get_named::<Num>("x")?;
        let item = ctx.item.map(|i| i.index as i64).unwrap_or(-1);
        record(&self.tag, format!("start {} {item}", ctx.node_id));
        if self.meet > 0 && !rendezvous(&self.tag, self.meet, Duration::from_secs(10)) {
            return Err(NodeError::msg(
                "rendezvous timed out: items did not run concurrently",
            ));
        }
        std::thread::sleep(Duration::from_millis(self.sleep_ms));
        if item == self.fail_on {
            return Err(NodeError::msg(format!("refusing item {item}")));
        }
        if item == self.panic_on {
            panic!("test panic on item {item}");
        }
        record(&self.tag, format!("end {} {item}", ctx.node_id));
        Ok(Outputs::new().with_named(
            "y",
            Num {
                x: x.x + self.add,
                payload: x.payload.clone(),
            },
        ))
    }
}
struct MapF;
impl NodeFactory for MapF {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new("test.map", NodeKind::Map, "adds a constant")
            .input(PortSpec::new("x", NUM, "input"))
            .input(PortSpec::new("extra", NUM, "unused optional input").optional())
            .output(PortSpec::new("y", NUM, "x + add"))
            .param(ParamSpec::float("add", 1.0, "constant").range(-100.0, 100.0))
            .param(ParamSpec::int("sleep_ms", 0, "sleep per call").range(0.0, 10000.0))
            .param(ParamSpec::int("fail_on", -1, "fail on this item"))
            .param(ParamSpec::int("panic_on", -1, "panic on this item"))
            .param(ParamSpec::int("meet", 0, "rendezvous of this many calls"))
            .param(ParamSpec::choice(
                "mode",
                &["fast", "slow"],
                "fast",
                "a choice",
            ))
            .param(ParamSpec::str_list(
                "aggregation",
                Some(&["mean", "max", "std"]),
                &["mean"],
                "a list",
            ))
            .param(ParamSpec::string("tag", "", "event log key"))
            .with_gpu()
            .with_weights()
    }
    fn build(&self, p: &Params, _: &BuildCtx) -> Result<NodeImpl, NodeError> {
        Ok(NodeImpl::Map(Box::new(Map {
            add: p.float("add")?,
            sleep_ms: p.usize("sleep_ms")? as u64,
            fail_on: p.int("fail_on")?,
            panic_on: p.int("panic_on")?,
            meet: p.usize("meet")?,
            tag: p.str("tag")?.into(),
        })))
    }
}

struct Gather {
    tag: String,
}
impl GatherNode for Gather {
    fn run(&self, _ctx: &RunCtx, inputs: &GatherInputs) -> Result<Outputs, NodeError> {
        let mut sum = 0.0;
        for (key, i) in &inputs.items {
            record(&self.tag, format!("gather {}", key.index));
            sum += i.get_named::<Num>("x")?.x;
        }
        Ok(Outputs::new().with_named(
            "sum",
            Num {
                x: sum,
                payload: vec![],
            },
        ))
    }
}
struct GatherF;
impl NodeFactory for GatherF {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new("test.gather", NodeKind::Gather, "sums all items")
            .input(PortSpec::new("x", NUM, "per item"))
            .output(PortSpec::new("sum", NUM, "sum"))
            .param(ParamSpec::string("tag", "", "event log key"))
    }
    fn build(&self, p: &Params, _: &BuildCtx) -> Result<NodeImpl, NodeError> {
        Ok(NodeImpl::Gather(Box::new(Gather {
            tag: p.str("tag")?.into(),
        })))
    }
}

struct Write {
    dir: std::path::PathBuf,
}
impl Write {
    fn rel(&self, ctx: &RunCtx) -> std::path::PathBuf {
        let name = ctx
            .item
            .map(|i| i.name.clone())
            .unwrap_or_else(|| "scene".into());
        self.dir.join(format!("{name}.txt"))
    }
}
impl MapNode for Write {
    fn run(&self, ctx: &RunCtx, inputs: &Inputs) -> Result<Outputs, NodeError> {
        let x = inputs.get_named::<Num>("x")?.x;
        ctx.write_atomic(&self.rel(ctx), |w| writeln!(w, "{x}"))?;
        Ok(Outputs::new())
    }
    fn outputs_exist(&self, ctx: &RunCtx) -> bool {
        ctx.output_path(&self.rel(ctx)).exists()
    }
}
struct WriteF;
impl NodeFactory for WriteF {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new("test.write", NodeKind::Map, "writes x to a text file")
            .input(PortSpec::new("x", NUM, "value"))
            .param(ParamSpec::output_path("dir", "values", "output folder"))
    }
    fn build(&self, p: &Params, _: &BuildCtx) -> Result<NodeImpl, NodeError> {
        Ok(NodeImpl::Map(Box::new(Write {
            dir: p.path("dir")?.to_path_buf(),
        })))
    }
}

struct TextF;
impl NodeFactory for TextF {
    fn descriptor(&self) -> NodeDescriptor {
        NodeDescriptor::new("test.text", NodeKind::Map, "reads a text file")
            .output(PortSpec::new("text", TEXT, "the text"))
            .param(ParamSpec::input_path(
                "file",
                PathKind::InputFile,
                "a file to read",
            ))
    }
    fn build(&self, p: &Params, _: &BuildCtx) -> Result<NodeImpl, NodeError> {
        let path = p.path("file")?.to_path_buf();
        struct T(std::path::PathBuf);
        impl MapNode for T {
            fn run(&self, _: &RunCtx, _: &Inputs) -> Result<Outputs, NodeError> {
                let _ = std::fs::read(&self.0).map_err(|e| NodeError::io(&self.0, e))?;
                Ok(Outputs::new())
            }
        }
        Ok(NodeImpl::Map(Box::new(T(path))))
    }
}

pub fn registry() -> Registry {
    let mut r = Registry::new();
    r.register(Arc::new(SourceF));
    r.register(Arc::new(MapF));
    r.register(Arc::new(GatherF));
    r.register(Arc::new(WriteF));
    r.register(Arc::new(TextF));
    r.set_trainer(crate::train::TrainerSpec {
        params: vec![ParamSpec::float("lr", 1e-3, "Learning rate").range(1e-12, 10.0)],
        validate: |p| match p.float("lr") {
            Ok(lr) if lr > 1.0 => vec![Problem::param("lr", "a test trainer takes lr <= 1")],
            _ => vec![],
        },
    });
    r
}

/// Write `files` (name, content) into a fresh temp dir.
pub fn write_files(files: &[(&str, &str)]) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for (name, text) in files {
        let p = dir.path().join(name);
        std::fs::create_dir_all(p.parent().unwrap_or(Path::new("."))).unwrap();
        std::fs::write(p, text).unwrap();
    }
    dir
}
