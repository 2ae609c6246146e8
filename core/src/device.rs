//! Devices: where a node runs. The GPU comes from the registry's
//! [`GpuProvider`], created on first use and shared by every GPU node of
//! the runs that use that registry.

use std::fmt;
use std::sync::{Arc, OnceLock};

/// The placement a graph asks for (`device = ...` on a node).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DeviceChoice {
    /// GPU when the node supports it and an adapter exists, else CPU.
    Auto,
    Cpu,
    Gpu,
}

impl DeviceChoice {
    pub const NAMES: [&'static str; 3] = ["auto", "cpu", "gpu"];

    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "auto" => Some(DeviceChoice::Auto),
            "cpu" => Some(DeviceChoice::Cpu),
            "gpu" => Some(DeviceChoice::Gpu),
            _ => None,
        }
    }
}

/// Where a node instance actually runs.
#[derive(Clone)]
pub enum Placement {
    Cpu,
    Gpu(Arc<GpuContext>),
}

impl Placement {
    pub fn is_gpu(&self) -> bool {
        matches!(self, Placement::Gpu(_))
    }
}

impl fmt::Display for Placement {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Placement::Cpu => f.write_str("cpu"),
            Placement::Gpu(g) => write!(f, "gpu ({})", g.name),
        }
    }
}

impl fmt::Debug for Placement {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Display::fmt(self, f)
    }
}

/// The process's GPU: a wgpu instance, adapter, device and queue.
pub struct GpuContext {
    /// Adapter name and graphics API, e.g. `llvmpipe (LLVM 15.0.6, 256 bits) (Vulkan)`.
    pub name: String,
    /// A software rasteriser (Mesa lavapipe, WARP): correct but far slower
    /// than the CPU backend, so `device = "auto"` does not choose it.
    pub software: bool,
    #[cfg(feature = "gpu")]
    pub instance: wgpu::Instance,
    #[cfg(feature = "gpu")]
    pub adapter: wgpu::Adapter,
    #[cfg(feature = "gpu")]
    pub device: wgpu::Device,
    #[cfg(feature = "gpu")]
    pub queue: wgpu::Queue,
}

/// Makes the GPU that the nodes placed on one share. The registry holds
/// one (`Registry::set_gpu_provider`): a node crate whose tensor library
/// must own the device (burn needs device features its compiler chooses)
/// provides its own, so one device and one wgpu exist.
pub trait GpuProvider: Send + Sync {
    /// The GPU, or why there is none.
    fn gpu(&self) -> Result<Arc<GpuContext>, GpuError>;
}

/// Why no GPU could be had. Cloneable because a provider creates its
/// device once and answers every later request with the same outcome; the
/// driver's own error is kept as its text for that reason.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum GpuError {
    #[error("GPU disabled by MVSFLOW_NO_GPU")]
    DisabledByEnv,
    #[error("mvsflow was built without the `gpu` feature")]
    NotBuilt,
    #[error("no GPU adapter found ({0}); install a Vulkan, Metal or DX12 driver")]
    NoAdapter(String),
    #[error("GPU adapter `{adapter}` refused a device: {reason}")]
    DeviceRefused { adapter: String, reason: String },
}

/// `MVSFLOW_NO_GPU=1` hides any adapter (to test the CPU fallback).
pub fn gpu_disabled_by_env() -> Result<(), GpuError> {
    if std::env::var_os("MVSFLOW_NO_GPU").is_some_and(|v| v != "0") {
        Err(GpuError::DisabledByEnv)
    } else {
        Ok(())
    }
}

/// wgpu's high-performance adapter, created on the first request and kept
/// by this provider (and the registries that share it).
#[derive(Default)]
pub struct WgpuProvider {
    context: OnceLock<Result<Arc<GpuContext>, GpuError>>,
}

impl GpuProvider for WgpuProvider {
    fn gpu(&self) -> Result<Arc<GpuContext>, GpuError> {
        self.context
            .get_or_init(|| {
                gpu_disabled_by_env()?;
                create_gpu().map(Arc::new)
            })
            .clone()
    }
}

#[cfg(feature = "gpu")]
fn create_gpu() -> Result<GpuContext, GpuError> {
    let instance =
        wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
        power_preference: wgpu::PowerPreference::HighPerformance,
        ..Default::default()
    }))
    .map_err(|e| GpuError::NoAdapter(format!("wgpu: {e}")))?;
    let info = adapter.get_info();
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some("mvsflow"),
        ..Default::default()
    }))
    .map_err(|e| GpuError::DeviceRefused {
        adapter: info.name.clone(),
        reason: e.to_string(),
    })?;
    let name = format!("{} ({:?})", info.name, info.backend);
    tracing::info!(adapter = %name, "GPU device created");
    let software = info.device_type == wgpu::DeviceType::Cpu;
    Ok(GpuContext {
        name,
        software,
        instance,
        adapter,
        device,
        queue,
    })
}

#[cfg(not(feature = "gpu"))]
fn create_gpu() -> Result<GpuContext, GpuError> {
    Err(GpuError::NotBuilt)
}
