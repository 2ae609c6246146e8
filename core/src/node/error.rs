//! Errors of nodes: messages, files (with the line), I/O, typed errors of the libraries below nodes kept as sources, and context.

use super::*;

/// An error raised by a node while building or running. The executor adds
/// the node id and item; the error itself names the file and line.
#[derive(Debug, thiserror::Error)]
pub enum NodeError {
    #[error("{0}")]
    Msg(String),
    #[error("{}{}: {message}", path.display(), line.map(|l| format!(":{l}")).unwrap_or_default())]
    File {
        path: PathBuf,
        line: Option<usize>,
        message: String,
    },
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: io::Error,
    },
    /// A typed error of a library below the node (a file format, the
    /// tensor layer, a codec), kept whole so `source()` walks its chain.
    #[error(transparent)]
    Source(Box<dyn std::error::Error + Send + Sync + 'static>),
    /// What the node was doing when `source` failed (`view `3`: ...`).
    #[error("{message}: {source}")]
    Context {
        message: String,
        #[source]
        source: Box<NodeError>,
    },
}

impl NodeError {
    pub fn msg(m: impl Into<String>) -> Self {
        NodeError::Msg(m.into())
    }
    pub fn file(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        NodeError::File {
            path: path.into(),
            line: None,
            message: message.into(),
        }
    }
    pub fn at_line(path: impl Into<PathBuf>, line: usize, message: impl Into<String>) -> Self {
        NodeError::File {
            path: path.into(),
            line: Some(line),
            message: message.into(),
        }
    }
    pub fn io(path: impl Into<PathBuf>, source: io::Error) -> Self {
        NodeError::Io {
            path: path.into(),
            source,
        }
    }
    /// Keep a typed error of a library as this error's source.
    pub fn from_source(source: impl std::error::Error + Send + Sync + 'static) -> Self {
        NodeError::Source(Box::new(source))
    }
    /// This error, with what the node was doing when it happened.
    pub fn context(self, message: impl Into<String>) -> Self {
        NodeError::Context {
            message: message.into(),
            source: Box::new(self),
        }
    }
}
