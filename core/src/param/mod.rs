//! Typed node parameters: their declared types, their values after
//! validation, and typed accessors for node code.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::node::NodeError;

mod declare;
mod field;
pub use declare::*;
pub use field::*;

/// What a path parameter points to; decides how it resolves and what
/// validation checks.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PathKind {
    /// An existing file, relative to the graph file.
    InputFile,
    /// An existing directory, relative to the graph file.
    InputDir,
    /// A file or directory to write, relative to the run's output directory.
    Output,
}

/// The declared type of a parameter.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ParamType {
    Bool,
    Int,
    Float,
    Str,
    /// One of a fixed set of strings.
    Enum {
        choices: Vec<String>,
    },
    Path {
        path: PathKind,
    },
    /// A list of strings, each optionally from a fixed set.
    StrList {
        choices: Option<Vec<String>>,
    },
    FloatList,
}

impl fmt::Display for ParamType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ParamType::Bool => f.write_str("bool"),
            ParamType::Int => f.write_str("integer"),
            ParamType::Float => f.write_str("float"),
            ParamType::Str => f.write_str("string"),
            ParamType::Enum { choices } => write!(f, "one of {}", quoted_list(choices)),
            ParamType::Path {
                path: PathKind::InputFile,
            } => f.write_str("path to a file"),
            ParamType::Path {
                path: PathKind::InputDir,
            } => f.write_str("path to a directory"),
            ParamType::Path {
                path: PathKind::Output,
            } => f.write_str("output path"),
            ParamType::StrList { choices: None } => f.write_str("list of strings"),
            ParamType::StrList { choices: Some(c) } => {
                write!(f, "list of {}", quoted_list(c))
            }
            ParamType::FloatList => f.write_str("list of numbers"),
        }
    }
}

pub(crate) fn quoted_list(items: &[String]) -> String {
    items
        .iter()
        .map(|c| format!("\"{c}\""))
        .collect::<Vec<_>>()
        .join(", ")
}

/// A parameter value after validation (paths already resolved).
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(untagged)]
pub enum ParamValue {
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Path(PathBuf),
    StrList(Vec<String>),
    FloatList(Vec<f64>),
}

impl fmt::Display for ParamValue {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ParamValue::Bool(b) => write!(f, "{b}"),
            ParamValue::Int(i) => write!(f, "{i}"),
            ParamValue::Float(x) => write!(f, "{x}"),
            ParamValue::Str(s) => write!(f, "\"{s}\""),
            ParamValue::Path(p) => write!(f, "\"{}\"", p.display()),
            ParamValue::StrList(v) => write!(f, "[{}]", quoted_list(v)),
            ParamValue::FloatList(v) => {
                let items: Vec<String> = v.iter().map(|x| x.to_string()).collect();
                write!(f, "[{}]", items.join(", "))
            }
        }
    }
}

/// The validated parameters of one node instance. Every declared parameter
/// is present (defaults filled in), so the accessors only fail when node code
/// asks for a parameter under the wrong name or type — a programming error
/// reported as a `NodeError`, not a panic.
#[derive(Clone, Debug, Default)]
pub struct Params {
    values: BTreeMap<String, ParamValue>,
}

impl Params {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn insert(&mut self, name: impl Into<String>, value: ParamValue) {
        self.values.insert(name.into(), value);
    }

    pub fn get(&self, name: &str) -> Option<&ParamValue> {
        self.values.get(name)
    }

    pub fn iter(&self) -> impl Iterator<Item = (&String, &ParamValue)> {
        self.values.iter()
    }

    pub(crate) fn wrong(name: &str, want: &str) -> NodeError {
        NodeError::msg(format!(
            "parameter `{name}` is not a {want} (node implementation error)"
        ))
    }

    pub fn bool(&self, name: &str) -> Result<bool, NodeError> {
        match self.values.get(name) {
            Some(ParamValue::Bool(b)) => Ok(*b),
            _ => Err(Self::wrong(name, "bool")),
        }
    }

    pub fn int(&self, name: &str) -> Result<i64, NodeError> {
        match self.values.get(name) {
            Some(ParamValue::Int(i)) => Ok(*i),
            _ => Err(Self::wrong(name, "integer")),
        }
    }

    /// A non-negative integer as `usize` (ranges are validated before, so a
    /// negative value here means the descriptor lacks a range).
    pub fn usize(&self, name: &str) -> Result<usize, NodeError> {
        let i = self.int(name)?;
        usize::try_from(i)
            .map_err(|_| NodeError::msg(format!("parameter `{name}` must be >= 0, got {i}")))
    }

    pub fn float(&self, name: &str) -> Result<f64, NodeError> {
        match self.values.get(name) {
            Some(ParamValue::Float(x)) => Ok(*x),
            Some(ParamValue::Int(i)) => Ok(*i as f64),
            _ => Err(Self::wrong(name, "float")),
        }
    }

    pub fn str(&self, name: &str) -> Result<&str, NodeError> {
        match self.values.get(name) {
            Some(ParamValue::Str(s)) => Ok(s),
            _ => Err(Self::wrong(name, "string")),
        }
    }

    pub fn path(&self, name: &str) -> Result<&Path, NodeError> {
        match self.values.get(name) {
            Some(ParamValue::Path(p)) => Ok(p),
            _ => Err(Self::wrong(name, "path")),
        }
    }

    /// An optional path: `None` when the parameter was left at an empty default.
    pub fn opt_path(&self, name: &str) -> Result<Option<&Path>, NodeError> {
        let p = self.path(name)?;
        Ok(if p.as_os_str().is_empty() {
            None
        } else {
            Some(p)
        })
    }

    pub fn str_list(&self, name: &str) -> Result<&[String], NodeError> {
        match self.values.get(name) {
            Some(ParamValue::StrList(v)) => Ok(v),
            _ => Err(Self::wrong(name, "list of strings")),
        }
    }

    pub fn float_list(&self, name: &str) -> Result<&[f64], NodeError> {
        match self.values.get(name) {
            Some(ParamValue::FloatList(v)) => Ok(v),
            _ => Err(Self::wrong(name, "list of numbers")),
        }
    }
}
