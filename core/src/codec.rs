//! Port values on disk: a codec per port type, so what reaches a gather node
//! can be stored by one process (`mvsflow run --shard i/n`) and read back by
//! another (`mvsflow run --gather`). Node crates register codecs for their
//! types ([`Registry::register_codec`]); a type registered as a plugin
//! tensor port is storable without one (dtype, shape and elements). Any
//! other type cannot be stored, which is an error naming the port.
//!
//! The byte layout is little-endian, length-prefixed and private to one
//! mvsflow version: shards and their gather run the same binary.

use std::any::Any;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use crate::registry::Registry;
use crate::tensor::{DType, HostData, TensorBuf, TensorData, TensorPort};
use crate::value::{PortType, Scalar, Value};

/// Why a value could not be encoded or decoded (a shard record that is
/// truncated, of another version, or of the wrong port type).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct CodecError(pub String);

impl From<String> for CodecError {
    fn from(m: String) -> Self {
        CodecError(m)
    }
}

impl From<&str> for CodecError {
    fn from(m: &str) -> Self {
        CodecError(m.to_string())
    }
}

/// How values of one port type are written and read.
pub trait PortCodec: Send + Sync {
    fn port_type(&self) -> PortType;
    /// Append `value` (of this port type) to `enc`.
    fn encode(&self, value: &Value, enc: &mut Encoder) -> Result<(), CodecError>;
    /// Read one value written by `encode`.
    fn decode(&self, dec: &mut Decoder) -> Result<Value, CodecError>;
}

/// Where shared records go: a large part several values hold (a view's
/// image, shared by every view set naming it) is written once per store.
pub trait SharedSink {
    fn contains(&self, key: &str) -> bool;
    fn put(&mut self, key: &str, bytes: Vec<u8>) -> Result<(), CodecError>;
}

/// Where shared records come from when decoding.
pub trait SharedSource: Sync {
    /// The bytes stored under `key`.
    fn get(&self, key: &str) -> Result<Arc<Vec<u8>>, CodecError>;
}

/// Builds the bytes of one value.
pub struct Encoder<'s> {
    buf: Vec<u8>,
    shared: &'s mut dyn SharedSink,
}

impl<'s> Encoder<'s> {
    pub fn new(shared: &'s mut dyn SharedSink) -> Self {
        Encoder {
            buf: Vec::new(),
            shared,
        }
    }
    pub fn into_bytes(self) -> Vec<u8> {
        self.buf
    }
    pub fn u8(&mut self, x: u8) {
        self.buf.push(x);
    }
    pub fn bool(&mut self, x: bool) {
        self.buf.push(x as u8);
    }
    pub fn u32(&mut self, x: u32) {
        self.buf.extend_from_slice(&x.to_le_bytes());
    }
    pub fn u64(&mut self, x: u64) {
        self.buf.extend_from_slice(&x.to_le_bytes());
    }
    pub fn usize(&mut self, x: usize) {
        self.u64(x as u64);
    }
    pub fn f32(&mut self, x: f32) {
        self.buf.extend_from_slice(&x.to_le_bytes());
    }
    pub fn f64(&mut self, x: f64) {
        self.buf.extend_from_slice(&x.to_le_bytes());
    }
    pub fn str(&mut self, s: &str) {
        self.bytes(s.as_bytes());
    }
    /// A length-prefixed byte string.
    pub fn bytes(&mut self, b: &[u8]) {
        self.usize(b.len());
        self.buf.extend_from_slice(b);
    }
    pub fn f32s(&mut self, v: &[f32]) {
        self.usize(v.len());
        self.buf.reserve(v.len() * 4);
        for x in v {
            self.buf.extend_from_slice(&x.to_le_bytes());
        }
    }
    pub fn f64s(&mut self, v: &[f64]) {
        self.usize(v.len());
        self.buf.reserve(v.len() * 8);
        for x in v {
            self.buf.extend_from_slice(&x.to_le_bytes());
        }
    }
    pub fn u64s(&mut self, v: &[u64]) {
        self.usize(v.len());
        for x in v {
            self.u64(*x);
        }
    }
    /// A shared record: only `key` goes into this value; the record itself
    /// (`write`'s bytes) is stored once under `key`. The codec chooses keys
    /// that name one thing within a run (`view/00000003`).
    pub fn shared(
        &mut self,
        key: &str,
        write: impl FnOnce(&mut Encoder) -> Result<(), CodecError>,
    ) -> Result<(), CodecError> {
        self.str(key);
        if !self.shared.contains(key) {
            let mut inner = Encoder {
                buf: Vec::new(),
                shared: &mut *self.shared,
            };
            write(&mut inner)?;
            let bytes = inner.buf;
            self.shared.put(key, bytes)?;
        }
        Ok(())
    }
}

/// Decoded shared records, so values that shared a part in the run that
/// stored them share it again (one image in memory, not one per view set).
#[derive(Default)]
pub struct SharedCache {
    values: Mutex<HashMap<String, Arc<dyn Any + Send + Sync>>>,
}

/// Reads the bytes of one value.
pub struct Decoder<'a> {
    buf: &'a [u8],
    pos: usize,
    shared: &'a dyn SharedSource,
    cache: &'a SharedCache,
}

impl<'a> Decoder<'a> {
    pub fn new(buf: &'a [u8], shared: &'a dyn SharedSource, cache: &'a SharedCache) -> Self {
        Decoder {
            buf,
            pos: 0,
            shared,
            cache,
        }
    }
    /// Whether every byte was read (a value that leaves bytes over was
    /// written by another codec).
    pub fn is_at_end(&self) -> bool {
        self.pos == self.buf.len()
    }
    pub fn position(&self) -> usize {
        self.pos
    }
    fn take(&mut self, n: usize) -> Result<&'a [u8], CodecError> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.buf.len())
            .ok_or_else(|| {
                format!(
                    "truncated: needs {n} more bytes at offset {}, {} left",
                    self.pos,
                    self.buf.len() - self.pos
                )
            })?;
        let s = &self.buf[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    fn array<const N: usize>(&mut self) -> Result<[u8; N], CodecError> {
        let s = self.take(N)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }
    pub fn u8(&mut self) -> Result<u8, CodecError> {
        Ok(self.take(1)?[0])
    }
    pub fn bool(&mut self) -> Result<bool, CodecError> {
        match self.u8()? {
            0 => Ok(false),
            1 => Ok(true),
            b => Err(format!("expected a bool (0 or 1), found {b}").into()),
        }
    }
    pub fn u32(&mut self) -> Result<u32, CodecError> {
        Ok(u32::from_le_bytes(self.array()?))
    }
    pub fn u64(&mut self) -> Result<u64, CodecError> {
        Ok(u64::from_le_bytes(self.array()?))
    }
    pub fn usize(&mut self) -> Result<usize, CodecError> {
        let x = self.u64()?;
        usize::try_from(x).map_err(|_| format!("length {x} does not fit this machine").into())
    }
    pub fn f32(&mut self) -> Result<f32, CodecError> {
        Ok(f32::from_le_bytes(self.array()?))
    }
    pub fn f64(&mut self) -> Result<f64, CodecError> {
        Ok(f64::from_le_bytes(self.array()?))
    }
    /// A length that `elem` bytes per element must still fit in the buffer
    /// (so a corrupt length fails here, not in a huge allocation).
    fn len_of(&mut self, elem: usize) -> Result<usize, CodecError> {
        let n = self.usize()?;
        let left = self.buf.len() - self.pos;
        if n.checked_mul(elem).is_none_or(|b| b > left) {
            return Err(format!(
                "truncated: a list of {n} elements of {elem} bytes at offset {}, {left} bytes left",
                self.pos
            )
            .into());
        }
        Ok(n)
    }
    pub fn bytes(&mut self) -> Result<&'a [u8], CodecError> {
        let n = self.len_of(1)?;
        self.take(n)
    }
    pub fn str(&mut self) -> Result<String, CodecError> {
        let b = self.bytes()?;
        String::from_utf8(b.to_vec()).map_err(|_| "a string is not UTF-8".into())
    }
    pub fn f32s(&mut self) -> Result<Vec<f32>, CodecError> {
        let n = self.len_of(4)?;
        let b = self.take(n * 4)?;
        Ok(b.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }
    pub fn f64s(&mut self) -> Result<Vec<f64>, CodecError> {
        let n = self.len_of(8)?;
        (0..n).map(|_| self.f64()).collect()
    }
    pub fn u64s(&mut self) -> Result<Vec<u64>, CodecError> {
        let n = self.len_of(8)?;
        (0..n).map(|_| self.u64()).collect()
    }
    /// Read a shared record written by [`Encoder::shared`]; decoded once
    /// per store load and shared after.
    pub fn shared<T: Any + Send + Sync>(
        &mut self,
        read: impl FnOnce(&mut Decoder) -> Result<T, CodecError>,
    ) -> Result<Arc<T>, CodecError> {
        let key = self.str()?;
        let cached = self
            .cache
            .values
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get(&key)
            .cloned();
        let any = match cached {
            Some(v) => v,
            None => {
                let bytes = self.shared.get(&key)?;
                let mut inner = Decoder::new(&bytes, self.shared, self.cache);
                let v = read(&mut inner).map_err(|e| format!("shared record `{key}`: {e}"))?;
                if !inner.is_at_end() {
                    return Err(format!(
                        "shared record `{key}`: {} bytes left over after the value",
                        bytes.len() - inner.position()
                    )
                    .into());
                }
                let v: Arc<dyn Any + Send + Sync> = Arc::new(v);
                self.cache
                    .values
                    .lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .insert(key.clone(), v.clone());
                v
            }
        };
        any.downcast::<T>()
            .map_err(|_| format!("shared record `{key}` holds another type of value").into())
    }
}

/// The codec for values of `port_type`: a registered one, else the tensor
/// form of a plugin tensor port type; `None`: the type cannot be stored.
pub fn codec_for(registry: &Registry, port_type: &str) -> Option<Arc<dyn PortCodec>> {
    if let Some(c) = registry.codec(port_type) {
        return Some(c);
    }
    registry
        .tensor_port(port_type)
        .map(|p| Arc::new(TensorPortCodec(p)) as Arc<dyn PortCodec>)
}

/// A tensor port type stored as its tensor: dtype, shape, elements.
struct TensorPortCodec(Arc<dyn TensorPort>);

impl PortCodec for TensorPortCodec {
    fn port_type(&self) -> PortType {
        self.0.port_type()
    }
    fn encode(&self, value: &Value, enc: &mut Encoder) -> Result<(), CodecError> {
        let t = self.0.view(value)?;
        enc.u64s(&t.shape.iter().map(|&d| d as u64).collect::<Vec<_>>());
        match t.data {
            HostData::F32(v) => {
                enc.u8(0);
                enc.f32s(v);
            }
            HostData::F64(v) => {
                enc.u8(1);
                enc.f64s(v);
            }
            HostData::I32(v) => {
                enc.u8(2);
                enc.usize(v.len());
                for x in v {
                    enc.u32(*x as u32);
                }
            }
            HostData::U8(v) => {
                enc.u8(3);
                enc.bytes(v);
            }
        }
        Ok(())
    }
    fn decode(&self, dec: &mut Decoder) -> Result<Value, CodecError> {
        let shape = dec
            .u64s()?
            .into_iter()
            .map(|d| usize::try_from(d).map_err(|_| format!("dimension {d} too large")))
            .collect::<Result<Vec<_>, _>>()?;
        let data = match dec.u8()? {
            0 => TensorData::F32(dec.f32s()?),
            1 => TensorData::F64(dec.f64s()?),
            2 => {
                let n = dec.len_of(4)?;
                TensorData::I32(
                    (0..n)
                        .map(|_| dec.u32().map(|x| x as i32))
                        .collect::<Result<_, _>>()?,
                )
            }
            3 => TensorData::U8(dec.bytes()?.to_vec()),
            t => return Err(format!("unknown tensor element tag {t}").into()),
        };
        let want = self.0.dtype();
        let found = match &data {
            TensorData::F32(_) => DType::F32,
            TensorData::F64(_) => DType::F64,
            TensorData::I32(_) => DType::I32,
            TensorData::U8(_) => DType::U8,
        };
        if found != want {
            return Err(format!(
                "a {} tensor is {want:?}, found {found:?}",
                self.0.port_type()
            )
            .into());
        }
        self.0.value(TensorBuf { shape, data }).map_err(CodecError)
    }
}

/// `Scalar` as its f64.
pub struct ScalarCodec;

impl PortCodec for ScalarCodec {
    fn port_type(&self) -> PortType {
        PortType("Scalar")
    }
    fn encode(&self, value: &Value, enc: &mut Encoder) -> Result<(), CodecError> {
        let s = value
            .downcast_ref::<Scalar>()
            .ok_or_else(|| format!("expected a Scalar, got a {}", value.port_type()))?;
        enc.f64(s.0);
        Ok(())
    }
    fn decode(&self, dec: &mut Decoder) -> Result<Value, CodecError> {
        Ok(Value::new(Scalar(dec.f64()?)))
    }
}

/// Helpers for codec tests and in-memory round trips: a sink and source
/// backed by a map.
#[derive(Default)]
pub struct MemoryShared {
    records: HashMap<String, Arc<Vec<u8>>>,
}

impl MemoryShared {
    pub fn len(&self) -> usize {
        self.records.len()
    }
    pub fn is_empty(&self) -> bool {
        self.records.is_empty()
    }
}

impl SharedSink for MemoryShared {
    fn contains(&self, key: &str) -> bool {
        self.records.contains_key(key)
    }
    fn put(&mut self, key: &str, bytes: Vec<u8>) -> Result<(), CodecError> {
        self.records.insert(key.to_string(), Arc::new(bytes));
        Ok(())
    }
}

impl SharedSource for MemoryShared {
    fn get(&self, key: &str) -> Result<Arc<Vec<u8>>, CodecError> {
        self.records
            .get(key)
            .cloned()
            .ok_or_else(|| CodecError::from(format!("no shared record `{key}`")))
    }
}

/// Encode `value` with `codec` and decode it again (in memory): what a
/// shard and its gather do, for codec tests.
pub fn round_trip(codec: &dyn PortCodec, value: &Value) -> Result<Value, CodecError> {
    let mut shared = MemoryShared::default();
    let bytes = {
        let mut enc = Encoder::new(&mut shared);
        codec.encode(value, &mut enc)?;
        enc.into_bytes()
    };
    let cache = SharedCache::default();
    let mut dec = Decoder::new(&bytes, &shared, &cache);
    let v = codec.decode(&mut dec)?;
    if !dec.is_at_end() {
        return Err("bytes left over after the value".into());
    }
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn primitives_round_trip_and_truncation_is_an_error() {
        let mut shared = MemoryShared::default();
        let mut enc = Encoder::new(&mut shared);
        enc.u32(7);
        enc.f64(-0.5);
        enc.str("vue");
        enc.f32s(&[1.0, f32::NAN, -3.0]);
        enc.shared("k", |e| {
            e.u64(99);
            Ok(())
        })
        .unwrap();
        enc.shared("k", |_| panic!("a shared record is written once"))
            .unwrap();
        let bytes = enc.into_bytes();
        assert_eq!(shared.len(), 1);
        let cache = SharedCache::default();
        let mut dec = Decoder::new(&bytes, &shared, &cache);
        assert_eq!(dec.u32().unwrap(), 7);
        assert_eq!(dec.f64().unwrap(), -0.5);
        assert_eq!(dec.str().unwrap(), "vue");
        let v = dec.f32s().unwrap();
        assert_eq!((v[0], v[2]), (1.0, -3.0));
        assert!(v[1].is_nan());
        let a = dec.shared(|d| d.u64()).unwrap();
        // The second reference to the record: decoded once, then shared.
        let b = dec
            .shared(|_| -> Result<u64, CodecError> { panic!("decoded once, then cached") })
            .unwrap();
        assert_eq!(*a, 99);
        assert!(Arc::ptr_eq(&a, &b));
        assert!(dec.is_at_end());
        let e = dec.u8().unwrap_err();
        assert!(e.0.contains("truncated"), "{e}");

        // A list length beyond the buffer fails before allocating.
        let mut shared = MemoryShared::default();
        let mut enc = Encoder::new(&mut shared);
        enc.u64(u64::MAX / 2);
        let bytes = enc.into_bytes();
        let mut dec = Decoder::new(&bytes, &shared, &cache);
        let e = dec.f32s().unwrap_err();
        assert!(e.0.contains("truncated"), "{e}");
    }

    #[test]
    fn scalar_round_trips() {
        let v = round_trip(&ScalarCodec, &Value::new(Scalar(2.25))).unwrap();
        assert_eq!(v.downcast_ref::<Scalar>(), Some(&Scalar(2.25)));
        let e = round_trip(&ScalarCodec, &Value::new(crate::value::Scalar(1.0)));
        assert!(e.is_ok());
    }
}
