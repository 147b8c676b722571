//! Typed stage params with documented defaults, from one declaration.
//!
//! [`stage_params!`](crate::stage_params) declares a params struct once: serde
//! derives with `deny_unknown_fields` and `default`, the `Default` impl from the
//! written defaults, and the doc table that `texpro-flow stages` prints, all from
//! the same lines, so docs and behaviour cannot drift apart.

use serde::Serialize;
use serde::de::DeserializeOwned;

/// One documented param, as `texpro-flow stages` prints it.
#[derive(Debug, Clone, Serialize)]
pub struct ParamDoc {
    pub name: &'static str,
    #[serde(rename = "type")]
    pub ty: &'static str,
    pub default: serde_json::Value,
    pub doc: String,
}

/// The params of a stage kind.
pub trait Params:
    Serialize + DeserializeOwned + Default + Clone + Send + Sync + std::fmt::Debug + 'static
{
    /// Every param with its type, default and doc.
    fn docs() -> Vec<ParamDoc>;
}

/// Declares a stage params struct with documented defaults.
///
/// ```
/// texpro_flow::stage_params! {
///     /// Params of an example stage.
///     pub struct ExampleParams {
///         /// Pixel threshold per part (appendix A.1).
///         pub threshold: u32 = 500,
///         /// Elevations in degrees.
///         pub elevations: Vec<f64> = vec![15.0, 45.0],
///     }
/// }
/// let p = ExampleParams::default();
/// assert_eq!(p.threshold, 500);
/// ```
#[macro_export]
macro_rules! stage_params {
    (
        $(#[$meta:meta])*
        pub struct $name:ident {
            $(
                $(#[doc = $doc:literal])*
                pub $field:ident : $ty:ty = $default:expr
            ),* $(,)?
        }
    ) => {
        $(#[$meta])*
        #[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
        #[serde(deny_unknown_fields, default)]
        pub struct $name {
            $( $(#[doc = $doc])* pub $field: $ty, )*
        }

        impl Default for $name {
            fn default() -> Self {
                Self { $( $field: $default, )* }
            }
        }

        impl $crate::stage::Params for $name {
            fn docs() -> Vec<$crate::stage::ParamDoc> {
                let defaults = <Self as Default>::default();
                vec![ $(
                    $crate::stage::ParamDoc {
                        name: stringify!($field),
                        ty: stringify!($ty),
                        default: serde_json::to_value(&defaults.$field)
                            .unwrap_or(serde_json::Value::Null),
                        doc: [$($doc),*].iter().map(|line| line.trim()).collect::<Vec<_>>().join(" "),
                    },
                )* ]
            }
        }
    };
}

/// Params of kinds that take none.
#[derive(Debug, Clone, Default, Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoParams {}

impl Params for NoParams {
    fn docs() -> Vec<ParamDoc> {
        Vec::new()
    }
}
