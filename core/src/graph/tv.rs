//! TOML values with their source locations, converted once from
//! `toml_edit` so the rest of the graph code works on one small tree.

use std::fmt;
use std::ops::Range;

use toml_edit::{Item, TableLike, Value};

use crate::diag::FileId;

/// A place in a graph file.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Loc {
    pub file: FileId,
    pub span: Range<usize>,
    /// Where relative input paths in this value resolve when not against
    /// the graph file's directory: the current directory for values given
    /// on the command line (`--set`), as every CLI resolves its arguments.
    pub base: Option<std::sync::Arc<std::path::Path>>,
}

impl Loc {
    pub fn new(file: FileId, span: Option<Range<usize>>) -> Self {
        Loc {
            file,
            span: span.unwrap_or(0..0),
            base: None,
        }
    }
    pub fn pair(&self) -> Option<(FileId, Range<usize>)> {
        Some((self.file, self.span.clone()))
    }
}

#[derive(Clone, Debug)]
pub struct Tv {
    pub kind: TvKind,
    pub loc: Loc,
}

#[derive(Clone, Debug)]
pub enum TvKind {
    Str(String),
    Int(i64),
    Float(f64),
    Bool(bool),
    Datetime(String),
    Array(Vec<Tv>),
    Table(Vec<Entry>),
}

#[derive(Clone, Debug)]
pub struct Entry {
    pub key: String,
    pub key_loc: Loc,
    pub value: Tv,
}

impl Tv {
    pub fn as_str(&self) -> Option<&str> {
        match &self.kind {
            TvKind::Str(s) => Some(s),
            _ => None,
        }
    }
    pub fn as_table(&self) -> Option<&[Entry]> {
        match &self.kind {
            TvKind::Table(t) => Some(t),
            _ => None,
        }
    }
    /// What kind of TOML value this is, for "expected X, found Y" messages.
    pub fn kind_name(&self) -> &'static str {
        match &self.kind {
            TvKind::Str(_) => "a string",
            TvKind::Int(_) => "an integer",
            TvKind::Float(_) => "a float",
            TvKind::Bool(_) => "a boolean",
            TvKind::Datetime(_) => "a date-time",
            TvKind::Array(_) => "an array",
            TvKind::Table(_) => "a table",
        }
    }
}

impl fmt::Display for Tv {
    /// The value as a user would write it inside a string (`${x}` splicing).
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.kind {
            TvKind::Str(s) => f.write_str(s),
            TvKind::Int(i) => write!(f, "{i}"),
            TvKind::Float(x) => write!(f, "{x}"),
            TvKind::Bool(b) => write!(f, "{b}"),
            TvKind::Datetime(d) => f.write_str(d),
            TvKind::Array(a) => {
                let parts: Vec<String> = a.iter().map(|v| v.to_string()).collect();
                write!(f, "[{}]", parts.join(", "))
            }
            TvKind::Table(_) => f.write_str("{...}"),
        }
    }
}

pub fn entry<'a>(table: &'a [Entry], key: &str) -> Option<&'a Entry> {
    table.iter().find(|e| e.key == key)
}

pub fn from_item(item: &Item, file: FileId) -> Option<Tv> {
    match item {
        Item::None => None,
        Item::Value(v) => Some(from_value(v, file)),
        Item::Table(t) => Some(Tv {
            kind: TvKind::Table(entries(t, file)),
            loc: Loc::new(file, t.span()),
        }),
        Item::ArrayOfTables(a) => Some(Tv {
            kind: TvKind::Array(
                a.iter()
                    .map(|t| Tv {
                        kind: TvKind::Table(entries(t, file)),
                        loc: Loc::new(file, t.span()),
                    })
                    .collect(),
            ),
            loc: Loc::new(file, a.span()),
        }),
    }
}

fn entries(t: &dyn TableLike, file: FileId) -> Vec<Entry> {
    let mut out = Vec::new();
    for (k, _) in t.iter() {
        let Some((key, item)) = t.get_key_value(k) else {
            continue;
        };
        let Some(value) = from_item(item, file) else {
            continue;
        };
        let key_loc = Loc::new(file, key.span());
        out.push(Entry {
            key: k.to_string(),
            key_loc,
            value,
        });
    }
    out
}

fn from_value(v: &Value, file: FileId) -> Tv {
    let loc = Loc::new(file, v.span());
    let kind = match v {
        Value::String(s) => TvKind::Str(s.value().clone()),
        Value::Integer(i) => TvKind::Int(*i.value()),
        Value::Float(x) => TvKind::Float(*x.value()),
        Value::Boolean(b) => TvKind::Bool(*b.value()),
        Value::Datetime(d) => TvKind::Datetime(d.value().to_string()),
        Value::Array(a) => TvKind::Array(a.iter().map(|x| from_value(x, file)).collect()),
        Value::InlineTable(t) => TvKind::Table(entries(t, file)),
    };
    Tv { kind, loc }
}

/// Parse a `--set name=value` value: a TOML literal when it is one
/// (`3`, `0.5`, `true`, `["mean","max"]`, `"quoted"`), else the raw string.
pub fn parse_cli_value(raw: &str) -> TvKind {
    match raw.parse::<Value>() {
        Ok(v) => from_value(&v, 0).kind,
        Err(_) => TvKind::Str(raw.to_string()),
    }
}
