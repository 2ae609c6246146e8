//! Values that flow along graph edges, and the port types that check edges
//! at link time.

use std::any::Any;
use std::fmt;
use std::sync::Arc;

/// The type of a port, by name. Node crates define their own
/// (`ViewSet`, `DepthMap`, `PointCloud`, ...); core only compares names, so it
/// stays free of any one domain. `PortType::ANY` accepts every type.
#[derive(Clone, Copy, PartialEq, Eq, Hash, Debug, PartialOrd, Ord)]
pub struct PortType(pub &'static str);

impl PortType {
    /// An input of this type accepts any value (used by generic sinks).
    pub const ANY: PortType = PortType("Any");

    /// Whether a value produced as `self` may feed an input declared as `input`.
    pub fn feeds(self, input: PortType) -> bool {
        self == input || input == PortType::ANY
    }
}

impl fmt::Display for PortType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.0)
    }
}

/// A value that can travel along an edge. `bytes` feeds the executor's
/// memory budget, so it should count the large buffers a value owns.
pub trait PortValue: Any + Send + Sync {
    /// The port type this value has (for error messages and checks).
    fn port_type(&self) -> PortType;
    /// Approximate heap bytes held by the value.
    fn bytes(&self) -> usize;
}

/// A shared, immutable value. Cloning is cheap; nodes never mutate inputs.
#[derive(Clone)]
pub struct Value(Arc<dyn PortValue>);

impl Value {
    pub fn new<T: PortValue>(v: T) -> Self {
        Value(Arc::new(v))
    }

    pub fn from_arc<T: PortValue>(v: Arc<T>) -> Self {
        Value(v)
    }

    pub fn port_type(&self) -> PortType {
        self.0.port_type()
    }

    pub fn bytes(&self) -> usize {
        self.0.bytes()
    }

    /// Whether both hold the very same value (one allocation).
    pub fn ptr_eq(&self, other: &Value) -> bool {
        Arc::ptr_eq(&self.0, &other.0)
    }

    /// Borrow the value as `T`, or `None` if it holds another type.
    pub fn downcast_ref<T: PortValue>(&self) -> Option<&T> {
        let any: &dyn Any = self.0.as_ref();
        any.downcast_ref::<T>()
    }

    /// Share the value as `Arc<T>`, or `None` if it holds another type.
    pub fn downcast_arc<T: PortValue>(&self) -> Option<Arc<T>> {
        let arc: Arc<dyn Any + Send + Sync> = self.0.clone();
        arc.downcast::<T>().ok()
    }
}

impl fmt::Debug for Value {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Value<{}>({} bytes)", self.port_type(), self.bytes())
    }
}

/// A plain number on a port (metrics, counters).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Scalar(pub f64);

impl crate::port::TypedValue for Scalar {
    const PORT_TYPE: PortType = PortType("Scalar");
    fn bytes(&self) -> usize {
        8
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn downcast_round_trip() {
        let v = Value::new(Scalar(2.5));
        assert_eq!(v.downcast_ref::<Scalar>(), Some(&Scalar(2.5)));
        assert_eq!(v.port_type(), PortType("Scalar"));
        assert_eq!(*v.downcast_arc::<Scalar>().unwrap(), Scalar(2.5));
    }

    #[test]
    fn any_accepts_everything() {
        assert!(PortType("DepthMap").feeds(PortType::ANY));
        assert!(!PortType("DepthMap").feeds(PortType("PointCloud")));
    }
}
