//! The port types plugins may use, and how each crosses the plugin
//! boundary as a tensor (core's plugin host knows none of them).

use mvsflow_core::tensor::{DType, HostData, HostTensor, TensorBuf, TensorData, TensorPort};
use mvsflow_core::{PortType, Registry};
use mvsflow_core::{TypedValue, Value};

use crate::scene::DepthMap;

/// A depth map is an H×W f32 tensor, row-major, top row first, 0 = no depth.
pub struct DepthMapPort;

impl TensorPort for DepthMapPort {
    fn port_type(&self) -> PortType {
        DepthMap::PORT_TYPE
    }
    fn dtype(&self) -> DType {
        DType::F32
    }
    fn dims(&self) -> &'static [&'static str] {
        &["H", "W"]
    }
    fn view<'a>(&self, v: &'a Value) -> Result<HostTensor<'a>, String> {
        let d = v
            .downcast_ref::<DepthMap>()
            .ok_or_else(|| format!("expected a DepthMap, got a {}", v.port_type()))?;
        Ok(HostTensor {
            shape: vec![d.height as usize, d.width as usize],
            data: HostData::F32(&d.data),
        })
    }
    fn value(&self, t: TensorBuf) -> Result<Value, String> {
        let (TensorData::F32(data), &[h, w]) = (t.data, t.shape.as_slice()) else {
            return Err("a DepthMap is an H×W f32 tensor".into());
        };
        let (Ok(height), Ok(width)) = (u32::try_from(h), u32::try_from(w)) else {
            return Err(format!("a {h}×{w} depth map is too large"));
        };
        Ok(Value::new(DepthMap {
            width,
            height,
            data,
        }))
    }
}

/// Register every tensor port type of this crate.
pub fn register(registry: &mut Registry) {
    registry.register_tensor_port(std::sync::Arc::new(DepthMapPort));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn depth_map_round_trips_as_a_tensor() {
        let mut d = DepthMap::new(3, 2);
        d.set(2, 1, 5.0);
        let v = Value::new(d.clone());
        let t = DepthMapPort.view(&v).unwrap();
        assert_eq!(t.shape, vec![2, 3]);
        let HostData::F32(data) = t.data else {
            panic!("f32")
        };
        assert_eq!(data[5], 5.0, "row-major, top row first");
        let back = DepthMapPort
            .value(TensorBuf {
                shape: t.shape.clone(),
                data: TensorData::F32(data.to_vec()),
            })
            .unwrap();
        assert_eq!(back.downcast_ref::<DepthMap>(), Some(&d));
    }
}
