//! From a node's placement to a burn device. On a GPU build burn creates
//! the process's one wgpu device (its compiler chooses the device features
//! it needs) and core adopts those handles, so every GPU node — burn's or
//! not — shares one device and one wgpu.

use burn::tensor::Device;
use mvsflow_core::Placement;

#[cfg(feature = "gpu")]
static BURN_GPU: std::sync::OnceLock<Device> = std::sync::OnceLock::new();

/// Let burn create the process GPU (called by `register_builtin`).
pub fn install() {
    #[cfg(feature = "gpu")]
    mvsflow_core::device::set_gpu_creator(create_gpu);
}

#[cfg(feature = "gpu")]
fn create_gpu() -> Result<mvsflow_core::GpuContext, String> {
    let (device, setup) = Device::wgpu_options()
        .init_with_setup()
        .map_err(|e| format!("no GPU adapter ({e})"))?;
    let info = setup.adapter.get_info();
    let _ = BURN_GPU.set(device);
    Ok(mvsflow_core::GpuContext {
        name: format!("{} ({:?})", info.name, info.backend),
        software: info.device_type == burn::tensor::wgpu::wgpu::DeviceType::Cpu,
        instance: setup.instance,
        adapter: setup.adapter,
        device: setup.device,
        queue: setup.queue,
    })
}

/// The burn device of a node being built: its placement's, under autodiff
/// when the node is built for training.
pub fn node_device(ctx: &mvsflow_core::BuildCtx) -> Device {
    let d = burn_device(ctx.placement);
    if ctx.training.is_some() {
        d.autodiff()
    } else {
        d
    }
}

/// The burn device for `placement`: flex on the CPU, burn's wgpu device
/// on the GPU.
pub fn burn_device(placement: &Placement) -> Device {
    match placement {
        Placement::Cpu => Device::flex(),
        #[cfg(feature = "gpu")]
        Placement::Gpu(_) => match BURN_GPU.get() {
            Some(d) => d.clone(),
            None => {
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
pub fn gpu_burn_device() -> Result<Device, String> {
    #[cfg(feature = "gpu")]
    {
        install();
        let ctx = mvsflow_core::device::gpu()?;
        Ok(burn_device(&Placement::Gpu(ctx)))
    }
    #[cfg(not(feature = "gpu"))]
    {
        Err("this build has no GPU support (feature `gpu` off)".into())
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
