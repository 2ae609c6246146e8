//! From a node's placement to a burn device, and the GPU provider that lets
//! burn create the GPU. On a GPU build burn creates the wgpu device (its
//! compiler chooses the device features it needs) and core adopts those
//! handles, so every GPU node — burn's or not — shares one device and one
//! wgpu.

use burn::backend::DispatchDevice;
use burn::tensor::Device;
use mvsflow_core::Placement;
use mvsflow_core::device::{GpuError, GpuProvider, gpu_disabled_by_env};

/// burn's wgpu device and core's handles to it. burn keeps one wgpu runtime
/// per device in its own process-wide state, so the device is process state
/// (not run state): made once, on the first request of any registry.
#[cfg(feature = "gpu")]
type BurnGpuState = Result<(Device, std::sync::Arc<mvsflow_core::GpuContext>), GpuError>;
#[cfg(feature = "gpu")]
static BURN_GPU: std::sync::OnceLock<BurnGpuState> = std::sync::OnceLock::new();

/// The GPU as burn creates it (`register_builtin` gives it to the registry).
pub struct BurnGpu;

impl GpuProvider for BurnGpu {
    fn gpu(&self) -> Result<std::sync::Arc<mvsflow_core::GpuContext>, GpuError> {
        gpu_disabled_by_env()?;
        #[cfg(feature = "gpu")]
        {
            BURN_GPU
                .get_or_init(|| {
                    let (device, ctx) = create_gpu()?;
                    Ok((device, std::sync::Arc::new(ctx)))
                })
                .clone()
                .map(|(_, ctx)| ctx)
        }
        #[cfg(not(feature = "gpu"))]
        {
            Err(GpuError::NotBuilt)
        }
    }
}

#[cfg(feature = "gpu")]
fn create_gpu() -> Result<(Device, mvsflow_core::GpuContext), GpuError> {
    let (device, setup) = Device::wgpu_options()
        .init_with_setup()
        .map_err(|e| GpuError::NoAdapter(e.to_string()))?;
    let info = setup.adapter.get_info();
    let ctx = mvsflow_core::GpuContext {
        name: format!("{} ({:?})", info.name, info.backend),
        software: info.device_type == burn::tensor::wgpu::wgpu::DeviceType::Cpu,
        instance: setup.instance,
        adapter: setup.adapter,
        device: setup.device,
        queue: setup.queue,
    };
    Ok((device, ctx))
}

/// The burn device of a node being built: its placement's, under autodiff
/// when the node is built for training.
pub fn node_device(ctx: &mvsflow_core::BuildCtx) -> Device {
    let d = burn_device(ctx.placement);
    if ctx.training { d.autodiff() } else { d }
}

/// The burn device for `placement`: flex on the CPU, burn's wgpu device
/// on the GPU.
pub fn burn_device(placement: &Placement) -> Device {
    match placement {
        Placement::Cpu => Device::flex(),
        #[cfg(feature = "gpu")]
        Placement::Gpu(_) => match BURN_GPU.get() {
            Some(Ok((d, _))) => d.clone(),
            _ => {
                tracing::warn!("the GPU was not created by burn; running on the CPU");
                Device::flex()
            }
        },
        #[cfg(not(feature = "gpu"))]
        Placement::Gpu(_) => Device::flex(),
    }
}

/// The process GPU as a burn device (created on first use), or why there is
/// none. For tools that pick a device themselves (parity, benchmark).
pub fn gpu_burn_device() -> Result<Device, GpuError> {
    #[cfg(feature = "gpu")]
    {
        let ctx = BurnGpu.gpu()?;
        Ok(burn_device(&Placement::Gpu(ctx)))
    }
    #[cfg(not(feature = "gpu"))]
    {
        Err(GpuError::NotBuilt)
    }
}

/// Tensor to host f32 values, as a node error on failure.
pub fn host_values<const D: usize>(
    t: burn::tensor::Tensor<D>,
) -> Result<Vec<f32>, mvsflow_core::NodeError> {
    t.try_into_data()
        .map_err(|e| {
            mvsflow_core::NodeError::msg(format!("reading a tensor from the device: {e:?}"))
        })?
        .try_into_vec::<f32>()
        .map_err(|e| {
            mvsflow_core::NodeError::msg(format!("reading a tensor from the device: {e:?}"))
        })
}

/// The identity of a device for the stores that keep one copy of a module
/// per device: the backend and whether it is under autodiff (an autodiff
/// device and its plain inner device hold separate copies). One GPU exists
/// per process, so the backend names the device.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct DeviceKey {
    pub gpu: bool,
    pub autodiff: bool,
}

impl DeviceKey {
    pub fn of(device: &Device) -> Self {
        DeviceKey {
            gpu: !on_cpu(device),
            autodiff: device.is_autodiff(),
        }
    }
}

/// The CPU (flex) backend, with or without autodiff.
pub fn on_cpu(device: &burn::tensor::Device) -> bool {
    matches!(
        device.clone().inner().as_dispatch(),
        DispatchDevice::Flex(_)
    )
}

/// The wgpu backend (CubeCL), with or without autodiff.
#[cfg(feature = "gpu")]
pub fn on_gpu(device: &burn::tensor::Device) -> bool {
    matches!(
        device.clone().inner().as_dispatch(),
        DispatchDevice::Cube(_)
    )
}
