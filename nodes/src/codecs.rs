//! On-disk codecs of the port types that reach gather nodes (view sets,
//! depth maps, clouds, metrics), for the shard store of `mvsflow run
//! --shard i/n` / `--gather` (core's `codec` module has the byte layer).
//! A view is a shared record keyed by its name and a hash of its content,
//! so every view set naming it stores and loads one copy of its image.

use std::sync::Arc;

use image::RgbImage;
use mvsflow_core::codec::{CodecError, Decoder, Encoder, PortCodec, ScalarCodec};
use mvsflow_core::{PortType, Registry, TypedValue, Value};
use nalgebra::{Matrix3, Matrix4};

use crate::eval::depth::{DepthMetrics, ErrorMap};
use crate::eval::{Metric, Metrics, Unit};
use crate::scene::{Camera, DepthMap, PointCloud, View, ViewSet};

/// Register the codec of every storable port type of this crate.
pub fn register(registry: &mut Registry) {
    registry.register_codec(Arc::new(ScalarCodec));
    registry.register_codec(Arc::new(ViewSetCodec));
    registry.register_codec(Arc::new(DepthMapCodec));
    registry.register_codec(Arc::new(PointCloudCodec));
    registry.register_codec(Arc::new(DepthMetricsCodec));
    registry.register_codec(Arc::new(ErrorMapCodec));
    registry.register_codec(Arc::new(MetricsCodec));
}

fn get<T: mvsflow_core::PortValue>(v: &Value, want: PortType) -> Result<&T, CodecError> {
    v.downcast_ref::<T>()
        .ok_or_else(|| format!("expected a {want}, got a {}", v.port_type()).into())
}

/// A fast 64-bit hash of a byte string, 8 bytes a step (content identity
/// of a view within one run, not security).
fn content_hash(mut h: u64, bytes: &[u8]) -> u64 {
    const K: u64 = 0x9E37_79B9_7F4A_7C15;
    let mut chunks = bytes.chunks_exact(8);
    for c in &mut chunks {
        let w = u64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]);
        h = (h.rotate_left(5) ^ w).wrapping_mul(K);
    }
    for &b in chunks.remainder() {
        h = (h.rotate_left(5) ^ b as u64).wrapping_mul(K);
    }
    (h ^ (h >> 29)).wrapping_mul(K) ^ bytes.len() as u64
}

fn encode_camera(c: &Camera, enc: &mut Encoder) {
    enc.f64s(c.pixel_from_cam.as_slice());
    enc.f64s(c.cam_from_world.as_slice());
    enc.u32(c.width);
    enc.u32(c.height);
}

fn decode_camera(dec: &mut Decoder) -> Result<Camera, CodecError> {
    let k = dec.f64s()?;
    let pose = dec.f64s()?;
    if k.len() != 9 || pose.len() != 16 {
        return Err(format!(
            "a camera has 9 + 16 numbers, found {} + {}",
            k.len(),
            pose.len()
        )
        .into());
    }
    Ok(Camera {
        pixel_from_cam: Matrix3::from_column_slice(&k),
        cam_from_world: Matrix4::from_column_slice(&pose),
        width: dec.u32()?,
        height: dec.u32()?,
    })
}

fn encode_depth(d: &DepthMap, enc: &mut Encoder) {
    enc.u32(d.width);
    enc.u32(d.height);
    enc.f32s(&d.data);
}

fn decode_grid(dec: &mut Decoder, what: &str) -> Result<(u32, u32, Vec<f32>), CodecError> {
    let width = dec.u32()?;
    let height = dec.u32()?;
    let data = dec.f32s()?;
    if data.len() as u64 != width as u64 * height as u64 {
        return Err(format!("a {width}x{height} {what} holds {} values", data.len()).into());
    }
    Ok((width, height, data))
}

fn decode_depth(dec: &mut Decoder) -> Result<DepthMap, CodecError> {
    let (width, height, data) = decode_grid(dec, "depth map")?;
    Ok(DepthMap {
        width,
        height,
        data,
    })
}

/// The shared record key of a view: its name and index, and a hash of
/// everything it holds (two sources with equal view names stay apart).
fn view_key(v: &View) -> String {
    let mut h = content_hash(0, v.image.as_raw());
    h = content_hash(
        h,
        &[
            v.image.width().to_le_bytes(),
            v.image.height().to_le_bytes(),
        ]
        .concat(),
    );
    let mut nums: Vec<u8> = Vec::with_capacity(8 * 30);
    for x in v
        .camera
        .pixel_from_cam
        .iter()
        .chain(v.camera.cam_from_world.iter())
    {
        nums.extend_from_slice(&x.to_le_bytes());
    }
    if let Some((lo, hi)) = v.depth_range {
        nums.extend_from_slice(&lo.to_le_bytes());
        nums.extend_from_slice(&hi.to_le_bytes());
    }
    h = content_hash(h, &nums);
    if let Some(d) = &v.gt_depth {
        let bytes: Vec<u8> = d.data.iter().flat_map(|x| x.to_le_bytes()).collect();
        h = content_hash(h, &bytes);
    }
    format!("view/{}/{}/{h:016x}", v.index, v.name)
}

fn encode_view(v: &View, enc: &mut Encoder) -> Result<(), CodecError> {
    enc.shared(&view_key(v), |e| {
        e.usize(v.index);
        e.str(&v.name);
        e.u32(v.image.width());
        e.u32(v.image.height());
        e.bytes(v.image.as_raw());
        encode_camera(&v.camera, e);
        match v.depth_range {
            Some((lo, hi)) => {
                e.bool(true);
                e.f64(lo);
                e.f64(hi);
            }
            None => e.bool(false),
        }
        match &v.gt_depth {
            Some(d) => {
                e.bool(true);
                encode_depth(d, e);
            }
            None => e.bool(false),
        }
        Ok(())
    })
}

fn decode_view(dec: &mut Decoder) -> Result<Arc<View>, CodecError> {
    dec.shared(|d| {
        let index = d.usize()?;
        let name = d.str()?;
        let (w, h) = (d.u32()?, d.u32()?);
        let raw = d.bytes()?.to_vec();
        let n = raw.len();
        let image = RgbImage::from_raw(w, h, raw)
            .ok_or_else(|| format!("view `{name}`: a {w}x{h} RGB image holds {n} bytes"))?;
        let camera = decode_camera(d)?;
        let depth_range = if d.bool()? {
            Some((d.f64()?, d.f64()?))
        } else {
            None
        };
        let gt_depth = if d.bool()? {
            Some(Arc::new(decode_depth(d)?))
        } else {
            None
        };
        Ok(View {
            index,
            name,
            image: Arc::new(image),
            camera,
            depth_range,
            gt_depth,
        })
    })
}

pub struct ViewSetCodec;

impl PortCodec for ViewSetCodec {
    fn port_type(&self) -> PortType {
        ViewSet::PORT_TYPE
    }
    fn encode(&self, value: &Value, enc: &mut Encoder) -> Result<(), CodecError> {
        let s: &ViewSet = get(value, ViewSet::PORT_TYPE)?;
        encode_view(&s.reference, enc)?;
        enc.usize(s.neighbours.len());
        for n in &s.neighbours {
            encode_view(n, enc)?;
        }
        enc.f64(s.scale);
        Ok(())
    }
    fn decode(&self, dec: &mut Decoder) -> Result<Value, CodecError> {
        let reference = decode_view(dec)?;
        let n = dec.usize()?;
        let neighbours = (0..n)
            .map(|_| decode_view(dec))
            .collect::<Result<Vec<_>, _>>()?;
        let scale = dec.f64()?;
        Ok(Value::new(ViewSet {
            reference,
            neighbours,
            scale,
        }))
    }
}

pub struct DepthMapCodec;

impl PortCodec for DepthMapCodec {
    fn port_type(&self) -> PortType {
        DepthMap::PORT_TYPE
    }
    fn encode(&self, value: &Value, enc: &mut Encoder) -> Result<(), CodecError> {
        encode_depth(get(value, DepthMap::PORT_TYPE)?, enc);
        Ok(())
    }
    fn decode(&self, dec: &mut Decoder) -> Result<Value, CodecError> {
        Ok(Value::new(decode_depth(dec)?))
    }
}

pub struct ErrorMapCodec;

impl PortCodec for ErrorMapCodec {
    fn port_type(&self) -> PortType {
        ErrorMap::PORT_TYPE
    }
    fn encode(&self, value: &Value, enc: &mut Encoder) -> Result<(), CodecError> {
        let e: &ErrorMap = get(value, ErrorMap::PORT_TYPE)?;
        enc.u32(e.width);
        enc.u32(e.height);
        enc.f32s(&e.data);
        Ok(())
    }
    fn decode(&self, dec: &mut Decoder) -> Result<Value, CodecError> {
        let (width, height, data) = decode_grid(dec, "error map")?;
        Ok(Value::new(ErrorMap {
            width,
            height,
            data,
        }))
    }
}

pub struct PointCloudCodec;

impl PortCodec for PointCloudCodec {
    fn port_type(&self) -> PortType {
        PointCloud::PORT_TYPE
    }
    fn encode(&self, value: &Value, enc: &mut Encoder) -> Result<(), CodecError> {
        let c: &PointCloud = get(value, PointCloud::PORT_TYPE)?;
        let flat: Vec<f32> = c.positions.iter().flatten().copied().collect();
        enc.f32s(&flat);
        let colors: Vec<u8> = c.colors.iter().flatten().copied().collect();
        enc.bytes(&colors);
        Ok(())
    }
    fn decode(&self, dec: &mut Decoder) -> Result<Value, CodecError> {
        let flat = dec.f32s()?;
        let colors = dec.bytes()?;
        if flat.len() % 3 != 0 || colors.len() % 3 != 0 {
            return Err("a point cloud holds triples".into());
        }
        Ok(Value::new(PointCloud {
            positions: flat.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect(),
            colors: colors.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
        }))
    }
}

pub struct DepthMetricsCodec;

impl PortCodec for DepthMetricsCodec {
    fn port_type(&self) -> PortType {
        DepthMetrics::PORT_TYPE
    }
    fn encode(&self, value: &Value, enc: &mut Encoder) -> Result<(), CodecError> {
        let m: &DepthMetrics = get(value, DepthMetrics::PORT_TYPE)?;
        enc.str(&m.view);
        enc.u64(m.gt_pixels);
        enc.u64(m.evaluated_pixels);
        enc.u64(m.invalid_predictions);
        enc.f64(m.sum_abs_rel);
        enc.f64(m.sum_squared_error);
        enc.f64s(&m.thresholds);
        enc.u64s(&m.within_counts);
        Ok(())
    }
    fn decode(&self, dec: &mut Decoder) -> Result<Value, CodecError> {
        let m = DepthMetrics {
            view: dec.str()?,
            gt_pixels: dec.u64()?,
            evaluated_pixels: dec.u64()?,
            invalid_predictions: dec.u64()?,
            sum_abs_rel: dec.f64()?,
            sum_squared_error: dec.f64()?,
            thresholds: dec.f64s()?,
            within_counts: dec.u64s()?,
        };
        if m.thresholds.len() != m.within_counts.len() {
            return Err(format!(
                "{} thresholds but {} counts",
                m.thresholds.len(),
                m.within_counts.len()
            )
            .into());
        }
        Ok(Value::new(m))
    }
}

pub struct MetricsCodec;

impl PortCodec for MetricsCodec {
    fn port_type(&self) -> PortType {
        Metrics::PORT_TYPE
    }
    fn encode(&self, value: &Value, enc: &mut Encoder) -> Result<(), CodecError> {
        let m: &Metrics = get(value, Metrics::PORT_TYPE)?;
        enc.str(&m.title);
        enc.usize(m.entries.len());
        for e in &m.entries {
            enc.str(&e.name);
            enc.f64(e.value);
            enc.u8(match e.unit {
                Unit::Share => 0,
                Unit::Length => 1,
                Unit::Ratio => 2,
            });
        }
        Ok(())
    }
    fn decode(&self, dec: &mut Decoder) -> Result<Value, CodecError> {
        let title = dec.str()?;
        let n = dec.usize()?;
        let mut entries = Vec::new();
        for _ in 0..n {
            let name = dec.str()?;
            let value = dec.f64()?;
            let unit = match dec.u8()? {
                0 => Unit::Share,
                1 => Unit::Length,
                2 => Unit::Ratio,
                u => return Err(format!("metric `{name}`: unknown unit tag {u}").into()),
            };
            entries.push(Metric { name, value, unit });
        }
        Ok(Value::new(Metrics { title, entries }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::{SceneParams, SyntheticScene};
    use mvsflow_core::codec::{MemoryShared, SharedCache, round_trip};

    #[test]
    fn view_sets_round_trip_sharing_each_view_once() {
        let scene = SyntheticScene::new(SceneParams {
            width: 16,
            height: 12,
            views: 3,
            neighbours: 2,
            seed: 1,
            ..Default::default()
        });
        let views: Vec<Arc<View>> = (0..3).map(|i| Arc::new(scene.render(i).unwrap())).collect();
        let sets: Vec<ViewSet> = (0..3)
            .map(|i| ViewSet {
                reference: views[i].clone(),
                neighbours: scene.neighbours[i]
                    .iter()
                    .map(|&j| views[j].clone())
                    .collect(),
                scale: 0.5,
            })
            .collect();
        let mut shared = MemoryShared::default();
        let mut encoded = Vec::new();
        for s in &sets {
            let mut enc = Encoder::new(&mut shared);
            ViewSetCodec
                .encode(&Value::new(s.clone()), &mut enc)
                .unwrap();
            encoded.push(enc.into_bytes());
        }
        // Three views, each stored once though every set names all three.
        assert_eq!(shared.len(), 3);
        let cache = SharedCache::default();
        let mut decoded = Vec::new();
        for (bytes, s) in encoded.iter().zip(&sets) {
            let mut dec = Decoder::new(bytes, &shared, &cache);
            let v = ViewSetCodec.decode(&mut dec).unwrap();
            assert!(dec.is_at_end());
            let d = v.downcast_ref::<ViewSet>().unwrap().clone();
            assert_eq!(d.reference.name, s.reference.name);
            assert_eq!(d.reference.image.as_raw(), s.reference.image.as_raw());
            assert_eq!(d.reference.camera, s.reference.camera);
            assert_eq!(d.reference.depth_range, s.reference.depth_range);
            assert_eq!(
                d.reference.gt_depth.as_deref(),
                s.reference.gt_depth.as_deref()
            );
            let names: Vec<&str> = d.neighbours.iter().map(|n| n.name.as_str()).collect();
            let want: Vec<&str> = s.neighbours.iter().map(|n| n.name.as_str()).collect();
            assert_eq!(names, want);
            assert_eq!(d.scale, 0.5);
            decoded.push(d);
        }
        // Decoded once: the reference of set 1 is the neighbour of set 0.
        let n0 = decoded[0]
            .neighbours
            .iter()
            .find(|n| n.name == decoded[1].reference.name)
            .unwrap();
        assert!(Arc::ptr_eq(n0, &decoded[1].reference));
    }

    #[test]
    fn depth_cloud_and_metrics_round_trip_bit_exactly() {
        let mut d = DepthMap::new(3, 2);
        d.set(1, 1, f32::from_bits(0x3f80_0001));
        d.set(2, 0, f32::NAN);
        let back = round_trip(&DepthMapCodec, &Value::new(d.clone())).unwrap();
        let back = back.downcast_ref::<DepthMap>().unwrap();
        let bits = |m: &DepthMap| m.data.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(back), bits(&d));

        let c = PointCloud {
            positions: vec![[1.0, 2.0, 3.0], [-0.5, 0.25, 1e-9]],
            colors: vec![[1, 2, 3], [250, 0, 9]],
        };
        let back = round_trip(&PointCloudCodec, &Value::new(c.clone())).unwrap();
        assert_eq!(back.downcast_ref::<PointCloud>(), Some(&c));

        let mut m = DepthMetrics::empty("00000001", &[0.01, 0.05]);
        m.gt_pixels = 12;
        m.within_counts = vec![3, 9];
        m.sum_abs_rel = 0.125;
        let back = round_trip(&DepthMetricsCodec, &Value::new(m.clone())).unwrap();
        assert_eq!(back.downcast_ref::<DepthMetrics>(), Some(&m));

        let mut t = Metrics::new("t");
        t.push("rmse", 0.5, Unit::Length);
        t.push("within 1%", f64::NAN, Unit::Share);
        let back = round_trip(&MetricsCodec, &Value::new(t.clone())).unwrap();
        let back = back.downcast_ref::<Metrics>().unwrap();
        assert_eq!(back.entries[0], t.entries[0]);
        assert!(back.entries[1].value.is_nan());

        // A value of another type is refused by name.
        let e = round_trip(&DepthMapCodec, &Value::new(c)).unwrap_err();
        assert_eq!(e.to_string(), "expected a DepthMap, got a PointCloud");
    }

    #[test]
    fn a_depth_map_with_the_wrong_element_count_is_refused() {
        let mut shared = MemoryShared::default();
        let mut enc = Encoder::new(&mut shared);
        enc.u32(3);
        enc.u32(2);
        enc.f32s(&[1.0; 5]);
        let bytes = enc.into_bytes();
        let cache = SharedCache::default();
        let mut dec = Decoder::new(&bytes, &shared, &cache);
        let e = DepthMapCodec.decode(&mut dec).err().unwrap();
        assert_eq!(e.to_string(), "a 3x2 depth map holds 5 values");
    }
}
