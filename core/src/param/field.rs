//! Rust types of parameters: how a field of a `node_params!` struct maps to a declared parameter type and back, the path wrappers, and enum parameters.

use super::*;

/// A Rust type that a parameter can have: its declared type, and the
/// conversions to and from the validated value. Implemented for the plain
/// types, the path wrappers and (through [`param_enum!`]) enums, so a
/// parameter struct declared with [`node_params!`] is the one declaration
/// of its parameters.
pub trait ParamField: Sized {
    fn param_type() -> ParamType;
    fn to_param(&self) -> ParamValue;
    fn from_param(v: &ParamValue) -> Option<Self>;
}

/// A parameter whose value is one of a fixed list of words.
pub trait ParamEnum: Sized + Copy + 'static {
    /// Every variant with its word, in declaration order.
    const VARIANTS: &'static [(&'static str, Self)];
    fn word(&self) -> &'static str;
    fn choices() -> Vec<String> {
        Self::VARIANTS.iter().map(|(w, _)| w.to_string()).collect()
    }
    fn from_word(s: &str) -> Option<Self> {
        Self::VARIANTS
            .iter()
            .find(|(w, _)| *w == s)
            .map(|(_, v)| *v)
    }
}

impl ParamField for bool {
    fn param_type() -> ParamType {
        ParamType::Bool
    }
    fn to_param(&self) -> ParamValue {
        ParamValue::Bool(*self)
    }
    fn from_param(v: &ParamValue) -> Option<Self> {
        match v {
            ParamValue::Bool(b) => Some(*b),
            _ => None,
        }
    }
}

macro_rules! int_field {
    ($($t:ty),*) => {$(
        impl ParamField for $t {
            fn param_type() -> ParamType {
                ParamType::Int
            }
            fn to_param(&self) -> ParamValue {
                ParamValue::Int(*self as i64)
            }
            /// Ranges are validated before; a value out of the type's range
            /// means the declaration lacks a range.
            fn from_param(v: &ParamValue) -> Option<Self> {
                match v {
                    ParamValue::Int(i) => <$t>::try_from(*i).ok(),
                    _ => None,
                }
            }
        }
    )*};
}
int_field!(i64, u64, usize, u32);

impl ParamField for f64 {
    fn param_type() -> ParamType {
        ParamType::Float
    }
    fn to_param(&self) -> ParamValue {
        ParamValue::Float(*self)
    }
    fn from_param(v: &ParamValue) -> Option<Self> {
        match v {
            ParamValue::Float(x) => Some(*x),
            ParamValue::Int(i) => Some(*i as f64),
            _ => None,
        }
    }
}

impl ParamField for String {
    fn param_type() -> ParamType {
        ParamType::Str
    }
    fn to_param(&self) -> ParamValue {
        ParamValue::Str(self.clone())
    }
    fn from_param(v: &ParamValue) -> Option<Self> {
        match v {
            ParamValue::Str(s) => Some(s.clone()),
            _ => None,
        }
    }
}

impl ParamField for Vec<String> {
    fn param_type() -> ParamType {
        ParamType::StrList { choices: None }
    }
    fn to_param(&self) -> ParamValue {
        ParamValue::StrList(self.clone())
    }
    fn from_param(v: &ParamValue) -> Option<Self> {
        match v {
            ParamValue::StrList(s) => Some(s.clone()),
            _ => None,
        }
    }
}

impl ParamField for Vec<f64> {
    fn param_type() -> ParamType {
        ParamType::FloatList
    }
    fn to_param(&self) -> ParamValue {
        ParamValue::FloatList(self.clone())
    }
    fn from_param(v: &ParamValue) -> Option<Self> {
        match v {
            ParamValue::FloatList(x) => Some(x.clone()),
            _ => None,
        }
    }
}

/// A list of words of one enum (`aggregation = ["mean", "max"]`).
impl<E: ParamEnum> ParamField for Vec<E> {
    fn param_type() -> ParamType {
        ParamType::StrList {
            choices: Some(E::choices()),
        }
    }
    fn to_param(&self) -> ParamValue {
        ParamValue::StrList(self.iter().map(|e| e.word().to_string()).collect())
    }
    fn from_param(v: &ParamValue) -> Option<Self> {
        match v {
            ParamValue::StrList(s) => s.iter().map(|w| E::from_word(w)).collect(),
            _ => None,
        }
    }
}

macro_rules! path_field {
    ($(#[$m:meta])* $name:ident, $kind:expr) => {
        $(#[$m])*
        #[derive(Clone, Debug, Default, PartialEq)]
        pub struct $name(pub PathBuf);

        impl $name {
            pub fn path(&self) -> &Path {
                &self.0
            }
            /// `None` for an optional path left empty.
            pub fn given(&self) -> Option<&Path> {
                (!self.0.as_os_str().is_empty()).then_some(self.0.as_path())
            }
        }

        impl From<&str> for $name {
            fn from(s: &str) -> Self {
                $name(PathBuf::from(s))
            }
        }

        impl ParamField for $name {
            fn param_type() -> ParamType {
                ParamType::Path { path: $kind }
            }
            fn to_param(&self) -> ParamValue {
                ParamValue::Path(self.0.clone())
            }
            fn from_param(v: &ParamValue) -> Option<Self> {
                match v {
                    ParamValue::Path(p) => Some($name(p.clone())),
                    _ => None,
                }
            }
        }
    };
}
path_field!(
    /// An existing file to read, relative to the graph file (`""` as the
    /// default: optional).
    InputFile,
    PathKind::InputFile
);
path_field!(
    /// An existing directory to read, relative to the graph file.
    InputDir,
    PathKind::InputDir
);
path_field!(
    /// A file or directory to write, relative to the run's output directory.
    OutputPath,
    PathKind::Output
);

/// A default as written in [`node_params!`]: the value itself, or a string
/// literal for a string or path parameter, or a slice for a list.
pub trait IntoDefault<T> {
    fn into_default(self) -> T;
}

impl<T> IntoDefault<T> for T {
    fn into_default(self) -> T {
        self
    }
}

impl IntoDefault<String> for &str {
    fn into_default(self) -> String {
        self.to_string()
    }
}

impl IntoDefault<Vec<String>> for &[&str] {
    fn into_default(self) -> Vec<String> {
        self.iter().map(|s| s.to_string()).collect()
    }
}

impl<E: Clone> IntoDefault<Vec<E>> for &[E] {
    fn into_default(self) -> Vec<E> {
        self.to_vec()
    }
}

impl<const N: usize> IntoDefault<Vec<f64>> for [f64; N] {
    fn into_default(self) -> Vec<f64> {
        self.to_vec()
    }
}

macro_rules! path_default {
    ($($t:ident),*) => {$(
        impl IntoDefault<$t> for &str {
            fn into_default(self) -> $t {
                $t(PathBuf::from(self))
            }
        }
    )*};
}
path_default!(InputFile, InputDir, OutputPath);

/// Read declared parameter `name` as `T` (the registry validated it, so a
/// failure is a declaration error, reported rather than panicking).
pub fn read_field<T: ParamField>(params: &Params, name: &str) -> Result<T, NodeError> {
    params
        .get(name)
        .and_then(T::from_param)
        .ok_or_else(|| Params::wrong(name, &T::param_type().to_string()))
}
