//! File formats that mvsflow reads and writes, apart from the nodes that
//! use them: depth maps (PFM, COLMAP dense `.bin`), point clouds (PLY),
//! MATLAB level-5 files (DTU's masks and planes), MVSNet `cam.txt` and
//! `pair.txt`, COLMAP sparse models, Tanks and Temples alignment and crop
//! files, colour maps and figures. Each reader has its own error type that
//! names the file (and line where there is one); nodes turn it into a
//! `NodeError` with `?`, keeping it as the source.

pub mod colmap;
pub mod colmap_dense;
pub mod colormap;
pub mod matlab;
pub mod mvsnet;
pub mod pfm;
pub mod plot;
pub mod ply;
pub mod tnt;

/// Declare a format's error type: the file, the line where known and what
/// is wrong in it, or the I/O error (kept as the source) that stopped the
/// read. The messages read `path:line: what`, as editors and compilers do.
macro_rules! format_error {
    ($(#[$meta:meta])* $name:ident) => {
        $(#[$meta])*
        #[derive(Debug, thiserror::Error)]
        pub enum $name {
            #[error(
                "{}{}: {message}",
                path.display(),
                line.map(|l| format!(":{l}")).unwrap_or_default()
            )]
            Invalid {
                path: std::path::PathBuf,
                line: Option<usize>,
                message: String,
            },
            #[error("{}: {source}", path.display())]
            Io {
                path: std::path::PathBuf,
                #[source]
                source: std::io::Error,
            },
        }

        #[allow(dead_code)]
        impl $name {
            /// What is wrong in the file at `path`.
            pub fn invalid(
                path: impl Into<std::path::PathBuf>,
                message: impl Into<String>,
            ) -> Self {
                $name::Invalid {
                    path: path.into(),
                    line: None,
                    message: message.into(),
                }
            }
            /// What is wrong at `line` (1-based) of the file at `path`.
            pub fn at_line(
                path: impl Into<std::path::PathBuf>,
                line: usize,
                message: impl Into<String>,
            ) -> Self {
                $name::Invalid {
                    path: path.into(),
                    line: Some(line),
                    message: message.into(),
                }
            }
            /// The file at `path` could not be read or written.
            pub fn io(path: impl Into<std::path::PathBuf>, source: std::io::Error) -> Self {
                $name::Io {
                    path: path.into(),
                    source,
                }
            }
        }

        impl From<$name> for mvsflow_core::NodeError {
            fn from(e: $name) -> Self {
                mvsflow_core::NodeError::from_source(e)
            }
        }
    };
}
pub(crate) use format_error;
