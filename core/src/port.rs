//! Typed ports: a node declares each port once, as a constant that carries
//! its name, its value type and its doc, and reads and writes values through
//! it (`inputs.get(DEPTH)`, `Outputs::new().with(DEPTH, map)`), so the
//! descriptor and the code cannot disagree on a name or a type.

use std::marker::PhantomData;

use crate::node::PortSpec;
use crate::value::{PortType, PortValue};

/// A value type whose port type is known at compile time. Implementing it
/// implements [`PortValue`] (the object-safe side the executor sees).
pub trait TypedValue: std::any::Any + Send + Sync {
    /// The port type, by name (`PortType("DepthMap")`).
    const PORT_TYPE: PortType;
    /// Approximate heap bytes held by the value (feeds the memory budget).
    fn bytes(&self) -> usize;
}

impl<T: TypedValue> PortValue for T {
    fn port_type(&self) -> PortType {
        T::PORT_TYPE
    }
    fn bytes(&self) -> usize {
        TypedValue::bytes(self)
    }
}

/// An input or output port of a node type, carrying values of type `T`.
pub struct Port<T> {
    name: &'static str,
    doc: &'static str,
    optional: bool,
    ty: PhantomData<fn() -> T>,
}

// Not derived: `T` itself need not be `Clone` for its port to be.
impl<T> Clone for Port<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for Port<T> {}

impl<T: TypedValue> Port<T> {
    /// A port named `name`; `doc` is what `mvsflow nodes` shows.
    pub const fn new(name: &'static str, doc: &'static str) -> Self {
        Port {
            name,
            doc,
            optional: false,
            ty: PhantomData,
        }
    }

    /// An input that may be left unconnected.
    pub const fn optional(mut self) -> Self {
        self.optional = true;
        self
    }

    pub const fn name(&self) -> &'static str {
        self.name
    }

    /// The port as the descriptor lists it.
    pub fn spec(&self) -> PortSpec {
        let spec = PortSpec::new(self.name, T::PORT_TYPE, self.doc);
        if self.optional { spec.optional() } else { spec }
    }
}

impl<T: TypedValue> From<Port<T>> for PortSpec {
    fn from(p: Port<T>) -> PortSpec {
        p.spec()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::node::{Inputs, Outputs};
    use crate::value::Value;

    struct Meters(f64);
    impl TypedValue for Meters {
        const PORT_TYPE: PortType = PortType("Meters");
        fn bytes(&self) -> usize {
            8
        }
    }
    const LENGTH: Port<Meters> = Port::new("length", "A length");

    #[test]
    fn a_port_declares_name_type_and_doc_once() {
        let spec = LENGTH.spec();
        assert_eq!(
            (spec.name.as_str(), spec.ty, spec.optional),
            ("length", PortType("Meters"), false)
        );
        assert!(LENGTH.optional().spec().optional);
        let out = Outputs::new().with(LENGTH, Meters(2.0));
        let mut inputs = Inputs::new();
        let (name, value) = out.values.into_iter().next().unwrap();
        assert_eq!(value.port_type(), PortType("Meters"));
        inputs.insert(name, value);
        assert_eq!(inputs.get(LENGTH).unwrap().0, 2.0);
        // A value of another type on the port is an error, not a panic.
        let mut wrong = Inputs::new();
        wrong.insert("length", Value::new(crate::value::Scalar(1.0)));
        let e = wrong.get(LENGTH).err().unwrap().to_string();
        assert_eq!(e, "input `length` holds a Scalar, not a Meters");
    }
}
