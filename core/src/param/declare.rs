//! The declaration macros: `param_enum!` for enum parameter types and `node_params!` for a node's parameter struct.

use super::*;

/// Declare an enum parameter type once: its variants and their words. It
/// implements [`ParamEnum`], [`ParamField`] (`one of "a", "b"`),
/// `Display` and `FromStr` (an error naming the choices).
#[macro_export]
macro_rules! param_enum {
    (
        $(#[$meta:meta])*
        $vis:vis enum $name:ident {
            $( $(#[$vmeta:meta])* $variant:ident = $word:literal ),+ $(,)?
        }
    ) => {
        $(#[$meta])*
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
        $vis enum $name {
            $( $(#[$vmeta])* $variant ),+
        }

        impl $crate::param::ParamEnum for $name {
            const VARIANTS: &'static [(&'static str, Self)] = &[$( ($word, $name::$variant) ),+];
            fn word(&self) -> &'static str {
                match self {
                    $( $name::$variant => $word ),+
                }
            }
        }

        impl $crate::param::ParamField for $name {
            fn param_type() -> $crate::param::ParamType {
                $crate::param::ParamType::Enum {
                    choices: <$name as $crate::param::ParamEnum>::choices(),
                }
            }
            fn to_param(&self) -> $crate::param::ParamValue {
                $crate::param::ParamValue::Str(
                    <$name as $crate::param::ParamEnum>::word(self).to_string(),
                )
            }
            fn from_param(v: &$crate::param::ParamValue) -> Option<Self> {
                match v {
                    $crate::param::ParamValue::Str(s) => {
                        <$name as $crate::param::ParamEnum>::from_word(s)
                    }
                    _ => None,
                }
            }
        }

        impl ::std::fmt::Display for $name {
            fn fmt(&self, f: &mut ::std::fmt::Formatter<'_>) -> ::std::fmt::Result {
                f.write_str(<$name as $crate::param::ParamEnum>::word(self))
            }
        }

        impl ::std::str::FromStr for $name {
            type Err = $crate::param::UnknownWord;
            fn from_str(s: &str) -> Result<Self, Self::Err> {
                <$name as $crate::param::ParamEnum>::from_word(s).ok_or_else(|| {
                    $crate::param::UnknownWord {
                        what: stringify!($name),
                        word: s.to_string(),
                        choices: <$name as $crate::param::ParamEnum>::choices(),
                    }
                })
            }
        }
    };
}

/// A word that is none of an enum parameter's choices.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("unknown {} `{word}` (one of {})", what.to_lowercase(), quoted_list(choices))]
pub struct UnknownWord {
    pub what: &'static str,
    pub word: String,
    pub choices: Vec<String>,
}

/// Declare a node's parameters once, as a struct: each field's doc comment
/// is its documentation, its type says its parameter type, `= value` its
/// default (no default: required) and `in [lo, hi]` its range (inclusive). The macro
/// writes the struct, `specs()` (what the descriptor lists, and so what
/// `mvsflow nodes` and validation see) and `from_params` (the values, typed).
///
/// ```
/// mvsflow_core::node_params! {
///     /// Parameters of `fusion.multires`.
///     pub struct MultiresParams {
///         /// Take the high-resolution depth where |low - high| < threshold · low
///         pub threshold: f64 = 0.02, in [0.0, 1.0];
///     }
/// }
/// let specs = MultiresParams::specs();
/// assert_eq!(specs[0].name, "threshold");
/// ```
#[macro_export]
macro_rules! node_params {
    (
        $(#[$meta:meta])*
        $vis:vis struct $name:ident {
            $(
                $(#[doc = $doc:literal])*
                $fvis:vis $field:ident : $ty:ty $(= $default:expr)? $(, in [$lo:expr, $hi:expr])? ;
            )*
        }
    ) => {
        $(#[$meta])*
        #[derive(Clone, Debug, PartialEq)]
        $vis struct $name {
            $( $(#[doc = $doc])* $fvis $field: $ty, )*
        }

        impl $name {
            /// The parameters as the node's descriptor declares them.
            #[allow(unused_mut, unused_assignments)]
            pub fn specs() -> Vec<$crate::node::ParamSpec> {
                vec![$({
                    let doc: &str = concat!($($doc),*).trim();
                    let mut default: Option<$crate::param::ParamValue> = None;
                    $(
                        let d: $ty = $crate::param::IntoDefault::into_default($default);
                        default = Some($crate::param::ParamField::to_param(&d));
                    )?
                    let mut range: Option<(f64, f64)> = None;
                    $( range = Some(($lo as f64, $hi as f64)); )?
                    $crate::node::ParamSpec {
                        name: stringify!($field).to_string(),
                        ty: <$ty as $crate::param::ParamField>::param_type(),
                        default,
                        range,
                        doc: doc.to_string(),
                    }
                }),*]
            }

            /// The validated parameters of a node instance, typed.
            pub fn from_params(
                params: &$crate::param::Params,
            ) -> Result<Self, $crate::node::NodeError> {
                Ok($name {
                    $( $field: $crate::param::read_field(params, stringify!($field))?, )*
                })
            }
        }
    };
}
