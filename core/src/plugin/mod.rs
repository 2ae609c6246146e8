//! The plugin host: loads shared libraries built against
//! `mvsflow-plugin-api`, checks their ABI version before any other call,
//! registers their nodes as `<plugin>.<node>`, and runs them with inputs
//! and outputs crossing as tensor views. A plugin is a trust boundary:
//! everything it returns is checked, every call is wrapped in
//! `catch_unwind`, and a library is never unloaded.
//!
//! Which port types cross as tensors is decided by the node crates
//! ([`TensorPort`]), so core stays free of any one domain.

use std::collections::HashSet;
use std::panic::catch_unwind;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use mvsflow_plugin_api as abi;
use mvsflow_plugin_api::StrRef;

use crate::graph::load::RESERVED_NODE_KEYS;
use crate::node::{
    BuildCtx, Inputs, MapNode, NodeDescriptor, NodeError, NodeFactory, NodeImpl, NodeKind, Outputs,
    ParamSpec, PortSpec, RunCtx,
};
use crate::param::{ParamType, ParamValue, Params};
use crate::registry::Registry;

mod call;
mod describe;
#[cfg(test)]
mod tests;

pub use crate::tensor::{HostData, HostTensor, TensorBuf, TensorData, TensorPort};
use call::*;
use describe::*;
pub use mvsflow_plugin_api::{ABI_VERSION, DType};

/// Why a plugin could not be loaded or registered. Every message names the
/// plugin file, and the node where one is at fault.
#[derive(Debug, thiserror::Error)]
pub enum PluginError {
    #[error("plugin `{}` does not exist", path.display())]
    NotFound { path: PathBuf },
    #[error("cannot load plugin `{}`: {reason}", path.display())]
    Open { path: PathBuf, reason: String },
    #[error("`{}` is not an mvsflow plugin: it exports no `{symbol}` symbol (a plugin calls `mvsflow_plugin_api::export_plugin!`)", path.display(), symbol = abi::ENTRY_SYMBOL)]
    NoEntry { path: PathBuf },
    #[error("plugin `{}` was built for plugin ABI version {found}, but this mvsflow speaks version {expected}: rebuild the plugin against a mvsflow-plugin-api with ABI_VERSION = {expected}", path.display())]
    AbiMismatch {
        path: PathBuf,
        found: u32,
        expected: u32,
    },
    #[error("plugin `{}`{}: {message}", path.display(), node.as_ref().map(|n| format!(", node `{n}`")).unwrap_or_default())]
    Invalid {
        path: PathBuf,
        node: Option<String>,
        message: String,
    },
    #[error("plugin `{}`: node type `{name}` is already registered {by}", path.display())]
    Duplicate {
        path: PathBuf,
        name: String,
        by: String,
    },
}

/// A loaded library and its validated table. Libraries are leaked on
/// purpose: unloading code whose values or callbacks may still be alive is
/// the classic plugin crash.
pub(super) struct Library {
    /// Canonical path: the identity of the library.
    pub(super) canonical: PathBuf,
    pub(super) name: String,
    pub(super) version: String,
    pub(super) info: &'static abi::PluginInfo,
}

// SAFETY: the plugin table is immutable and lives for the process (ABI
// contract: "stays valid and unchanged for the life of the process"), and
// its run functions may be called from any thread.
unsafe impl Send for Library {}
unsafe impl Sync for Library {}

/// Every library opened by this process, so opening one twice calls its
/// entry once. Process state, not run state: a loaded library stays mapped
/// for the life of the process (docs/architecture.md "Plugins": never unloaded).
pub(super) fn libraries() -> &'static Mutex<Vec<Arc<Library>>> {
    static L: std::sync::OnceLock<Mutex<Vec<Arc<Library>>>> = std::sync::OnceLock::new();
    L.get_or_init(Default::default)
}

/// What loading a plugin added.
#[derive(Clone, Debug)]
pub struct Loaded {
    pub name: String,
    pub version: String,
    pub path: PathBuf,
    /// Registry names of its node types.
    pub nodes: Vec<String>,
}

/// Load the plugin at `path` and register its node types in `registry`.
/// Loading a library whose nodes are already registered from the same file
/// is a no-op; a name registered by anything else is an error.
pub fn load_plugin(registry: &mut Registry, path: &Path) -> Result<Loaded, PluginError> {
    let lib = open(path)?;
    register(registry, &lib, path)
}

pub(super) fn register(
    registry: &mut Registry,
    lib: &Arc<Library>,
    path: &Path,
) -> Result<Loaded, PluginError> {
    let origin = lib.canonical.display().to_string();
    let factories = describe(lib, path, registry)?;
    let mut names = Vec::new();
    let mut fresh = Vec::new();
    for f in factories {
        let name = f.ty.descriptor.name.clone();
        if let Some(existing) = registry.get(&name) {
            match &existing.descriptor.origin {
                Some(o) if *o == origin => {}
                Some(o) => {
                    return Err(PluginError::Duplicate {
                        path: path.into(),
                        name,
                        by: format!("by plugin `{o}`"),
                    });
                }
                None => {
                    return Err(PluginError::Duplicate {
                        path: path.into(),
                        name,
                        by: "as a built-in node".into(),
                    });
                }
            }
        } else {
            fresh.push(f);
        }
        names.push(name);
    }
    for f in fresh {
        registry.register(Arc::new(f));
    }
    tracing::info!(plugin = %lib.name, version = %lib.version, path = %path.display(), "loaded plugin");
    Ok(Loaded {
        name: lib.name.clone(),
        version: lib.version.clone(),
        path: lib.canonical.clone(),
        nodes: names,
    })
}

pub(super) fn open(path: &Path) -> Result<Arc<Library>, PluginError> {
    let canonical = path
        .canonicalize()
        .map_err(|_| PluginError::NotFound { path: path.into() })?;
    if !canonical.is_file() {
        return Err(PluginError::Open {
            path: path.into(),
            reason: "not a file".into(),
        });
    }
    let mut libs = libraries()
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    if let Some(lib) = libs.iter().find(|l| l.canonical == canonical) {
        return Ok(lib.clone());
    }
    let invalid = |message: String| PluginError::Invalid {
        path: path.into(),
        node: None,
        message,
    };
    // SAFETY: loading a library runs its initialisers; that is what loading
    // a plugin means, and the user named this file as one.
    let lib = unsafe { libloading::Library::new(&canonical) }.map_err(|e| PluginError::Open {
        path: path.into(),
        reason: e.to_string(),
    })?;
    // Never unloaded (see `Library`).
    let lib: &'static libloading::Library = Box::leak(Box::new(lib));
    // SAFETY: the symbol's type is fixed by the ABI; a library exporting the
    // name with another type breaks the contract it claims to follow.
    let entry: abi::EntryFn = unsafe {
        *lib.get::<abi::EntryFn>(abi::ENTRY_SYMBOL.as_bytes())
            .map_err(|_| PluginError::NoEntry { path: path.into() })?
    };
    // SAFETY: the entry takes no arguments; a panic cannot unwind out of an
    // `extern "C"` function, but host-side unwinding is still caught.
    let info = catch_unwind(|| unsafe { entry() })
        .map_err(|_| invalid("its entry point panicked".into()))?;
    let lib = adopt(path, canonical, info)?;
    libs.push(lib.clone());
    Ok(lib)
}

/// Check the table an entry point returned: the ABI version first, then
/// the plugin's name and version.
pub(super) fn adopt(
    path: &Path,
    canonical: PathBuf,
    info: *const abi::PluginInfo,
) -> Result<Arc<Library>, PluginError> {
    let invalid = |message: String| PluginError::Invalid {
        path: path.into(),
        node: None,
        message,
    };
    if info.is_null() {
        return Err(invalid(format!(
            "its entry point `{}` returned no plugin table (did describing the plugin panic?)",
            abi::ENTRY_SYMBOL
        )));
    }
    // SAFETY: non-null and, by the ABI, a static table whose first field is
    // the ABI version in every version; nothing else is read before it is checked.
    let found = unsafe { std::ptr::addr_of!((*info).abi_version).read() };
    if found != abi::ABI_VERSION {
        return Err(PluginError::AbiMismatch {
            path: path.into(),
            found,
            expected: abi::ABI_VERSION,
        });
    }
    // SAFETY: same version, so the layout is this crate's `PluginInfo`.
    let info: &'static abi::PluginInfo = unsafe { &*info };
    let name = text(info.name).map_err(|e| invalid(format!("plugin name: {e}")))?;
    if !is_identifier(&name) {
        return Err(invalid(format!(
            "plugin name `{name}` is not a valid namespace (lowercase letters, digits and `_`, starting with a letter)"
        )));
    }
    let version = text(info.version).map_err(|e| invalid(format!("plugin version: {e}")))?;
    Ok(Arc::new(Library {
        canonical,
        name,
        version,
        info,
    }))
}

/// Copy a plugin string (valid for the life of the table).
pub(super) fn text(s: StrRef) -> Result<String, String> {
    // SAFETY: descriptor strings live as long as the plugin table.
    unsafe { s.to_str() }.map(str::to_string)
}

pub(super) fn is_identifier(s: &str) -> bool {
    let mut chars = s.chars();
    chars.next().is_some_and(|c| c.is_ascii_lowercase())
        && chars.all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_')
}

/// A plugin array as a slice (empty for count 0).
///
/// # Safety
/// `ptr` points to `count` elements that live as long as the plugin table.
pub(super) unsafe fn array<'a, T>(
    ptr: *const T,
    count: usize,
    what: &str,
) -> Result<&'a [T], String> {
    if count == 0 {
        return Ok(&[]);
    }
    if ptr.is_null() {
        return Err(format!("{what}: null array with {count} entries"));
    }
    // SAFETY: by the caller's promise.
    Ok(unsafe { std::slice::from_raw_parts(ptr, count) })
}
