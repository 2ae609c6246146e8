//! `run.json`: what a run was (its graph, settings and command line) and
//! what it did (status, timings per node, files), written into the output
//! directory when the run starts and again when it ends. The HTML report
//! (`mvsflow report DIR`) is built from it and the files beside it, so a
//! run that was killed still has its graph and settings on record.

use std::collections::BTreeMap;
use std::io;
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};

use crate::graph::Graph;
use crate::output::write_atomic;
use crate::param::ParamValue;

/// The manifest's file name inside the output directory.
pub const MANIFEST: &str = "run.json";

/// Version of the manifest's layout; readers refuse newer ones.
pub const MANIFEST_FORMAT: u32 = 1;

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunManifest {
    pub format: u32,
    /// `run`, `gather` or `train`.
    pub kind: String,
    pub graph: GraphRecord,
    /// The command line, as the process received it.
    pub command: Vec<String>,
    pub mvsflow_version: String,
    /// The CPU's model name (`/proc/cpuinfo`), empty where unknown.
    pub cpu: String,
    /// Worker threads (0 = one per core).
    pub threads: usize,
    pub pid: u32,
    /// Seconds since the Unix epoch.
    pub started: f64,
    pub finished: Option<f64>,
    /// `running` (also what a killed run leaves), `finished` or `failed`.
    pub status: String,
    pub error: Option<String>,
    pub items: usize,
    pub items_skipped: usize,
    /// Per node: how often it ran and for how long (empty for training).
    pub node_stats: Vec<NodeStat>,
    /// Files the run wrote, relative to the output directory.
    pub files: Vec<PathBuf>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct GraphRecord {
    pub name: String,
    pub description: String,
    pub nodes: Vec<NodeRecord>,
    pub edges: Vec<EdgeRecord>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct NodeRecord {
    pub id: String,
    #[serde(rename = "type")]
    pub type_name: String,
    /// Every parameter with its value after `--set` and defaults (paths
    /// as strings, lists as arrays).
    pub params: BTreeMap<String, serde_json::Value>,
    pub device: String,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EdgeRecord {
    pub from: String,
    pub from_port: String,
    pub to: String,
    pub to_port: String,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct NodeStat {
    pub id: String,
    pub runs: usize,
    pub seconds: f64,
}

impl GraphRecord {
    pub fn of(graph: &Graph) -> Self {
        let id = |i: usize| graph.nodes[i].id.clone();
        GraphRecord {
            name: graph.name.clone(),
            description: graph.description.clone(),
            nodes: graph
                .nodes
                .iter()
                .map(|n| NodeRecord {
                    id: n.id.clone(),
                    type_name: n.type_name.clone(),
                    params: n
                        .params
                        .iter()
                        .map(|(k, v)| (k.clone(), json_value(v)))
                        .collect(),
                    device: format!("{:?}", n.device).to_lowercase(),
                })
                .collect(),
            edges: graph
                .edges
                .iter()
                .map(|e| EdgeRecord {
                    from: id(e.from),
                    from_port: e.from_port.clone(),
                    to: id(e.to),
                    to_port: e.to_port.clone(),
                })
                .collect(),
        }
    }

    /// The node that feeds input `port` of node `id`.
    pub fn source_of(&self, id: &str, port: &str) -> Option<(&str, &str)> {
        self.edges
            .iter()
            .find(|e| e.to == id && e.to_port == port)
            .map(|e| (e.from.as_str(), e.from_port.as_str()))
    }

    pub fn node(&self, id: &str) -> Option<&NodeRecord> {
        self.nodes.iter().find(|n| n.id == id)
    }
}

fn json_value(v: &ParamValue) -> serde_json::Value {
    use serde_json::Value;
    match v {
        ParamValue::Bool(b) => Value::from(*b),
        ParamValue::Int(i) => Value::from(*i),
        ParamValue::Float(x) => Value::from(*x),
        ParamValue::Str(s) => Value::from(s.as_str()),
        ParamValue::Path(p) => Value::from(p.to_string_lossy().into_owned()),
        ParamValue::StrList(l) => Value::from(l.clone()),
        ParamValue::FloatList(l) => Value::from(l.clone()),
    }
}

impl NodeRecord {
    /// A parameter that is a string or a path.
    pub fn str_param(&self, name: &str) -> Option<&str> {
        self.params.get(name).and_then(|v| v.as_str())
    }

    /// A parameter that is a number.
    pub fn num_param(&self, name: &str) -> Option<f64> {
        self.params.get(name).and_then(|v| v.as_f64())
    }
}

impl RunManifest {
    /// The manifest of a run of `graph` starting now.
    pub fn start(kind: &str, graph: &Graph, threads: usize) -> Self {
        RunManifest {
            format: MANIFEST_FORMAT,
            kind: kind.into(),
            graph: GraphRecord::of(graph),
            command: std::env::args().collect(),
            mvsflow_version: env!("CARGO_PKG_VERSION").into(),
            cpu: cpu_model(),
            threads,
            pid: std::process::id(),
            started: unix_now(),
            finished: None,
            status: "running".into(),
            error: None,
            items: 0,
            items_skipped: 0,
            node_stats: vec![],
            files: vec![],
        }
    }

    /// Record the end of the run: its error (if any), what each node did
    /// and the files it wrote (absolute or relative to `out_dir`).
    pub fn finish(
        &mut self,
        out_dir: &Path,
        error: Option<String>,
        node_stats: &[(String, usize, Duration)],
        files: &[PathBuf],
    ) {
        self.finished = Some(unix_now());
        self.status = if error.is_some() {
            "failed"
        } else {
            "finished"
        }
        .into();
        self.error = error;
        self.node_stats = node_stats
            .iter()
            .map(|(id, runs, t)| NodeStat {
                id: id.clone(),
                runs: *runs,
                seconds: t.as_secs_f64(),
            })
            .collect();
        self.files = files
            .iter()
            .map(|f| f.strip_prefix(out_dir).unwrap_or(f).to_path_buf())
            .collect();
    }

    pub fn write(&self, out_dir: &Path) -> io::Result<()> {
        let text = serde_json::to_string_pretty(self).map_err(io::Error::other)?;
        write_atomic(&out_dir.join(MANIFEST), |w| w.write_all(text.as_bytes()))
    }

    /// Read `DIR/run.json`.
    pub fn read(out_dir: &Path) -> io::Result<Self> {
        let path = out_dir.join(MANIFEST);
        let text = std::fs::read_to_string(&path)?;
        let m: RunManifest = serde_json::from_str(&text).map_err(|e| {
            io::Error::new(
                io::ErrorKind::InvalidData,
                format!("{}: {e}", path.display()),
            )
        })?;
        if m.format > MANIFEST_FORMAT {
            return Err(io::Error::new(
                io::ErrorKind::InvalidData,
                format!(
                    "{}: manifest format {} is newer than this mvsflow reads ({MANIFEST_FORMAT})",
                    path.display(),
                    m.format
                ),
            ));
        }
        Ok(m)
    }

    /// Seconds from start to end, or to now while it is running.
    pub fn elapsed(&self) -> f64 {
        self.finished.unwrap_or_else(unix_now) - self.started
    }
}

fn unix_now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// The CPU's model name from Linux `/proc/cpuinfo`; empty elsewhere.
pub fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_default()
}
