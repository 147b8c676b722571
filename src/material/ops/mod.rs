//! The op registry: what every node kind takes (inputs, typed parameters with
//! ranges and docs), what it produces, and its forward and adjoint kernels.
//!
//! Ops live in one file per family, each op's forward pass next to its
//! hand-written adjoint (vector-Jacobian product): [`generators`] (uniform
//! values, noises, cells), [`patterns`] (bricks, tiles, stripes, weave,
//! gradients), [`filters`] (per-pixel colour and value maps) and [`spatial`]
//! (blur, warps, transforms, height to normal). The graph (see
//! [`super::graph`]) drives them; this module only describes them.
//!
//! Continuous parameters have a documented `[min, max]` range; those marked
//! differentiable are exposed to optimisers normalised to `[0, 1]`. Integers,
//! enums and seeds are fixed.

pub mod filters;
pub mod generators;
pub mod patterns;
pub mod spatial;

use super::image::Image;

/// What flows along an edge: one grey channel or three colour channels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// One channel (height, masks, roughness, ...).
    Grey,
    /// Three channels (base colour, encoded normals, ...).
    Colour,
}

impl Kind {
    /// Channels per pixel.
    pub fn channels(self) -> usize {
        match self {
            Kind::Grey => 1,
            Kind::Colour => 3,
        }
    }

    /// `grey` or `colour`, for messages.
    pub fn name(self) -> &'static str {
        match self {
            Kind::Grey => "grey",
            Kind::Colour => "colour",
        }
    }
}

/// What an input slot accepts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InKind {
    /// Grey only.
    Grey,
    /// Colour only.
    Colour,
    /// Either; all `Any` inputs of a node must agree, and set its output kind.
    Any,
}

/// What an op produces.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutKind {
    /// Always grey.
    Grey,
    /// Always colour.
    Colour,
    /// The kind of the op's `Any` inputs.
    AsInput,
}

/// One input slot.
#[derive(Debug)]
pub struct InputSpec {
    /// Name used in graph files (`inputs = { name = "node" }`).
    pub name: &'static str,
    /// Accepted kind.
    pub kind: InKind,
    /// Whether the slot may be left unconnected.
    pub optional: bool,
}

/// The type, range and default of a parameter.
#[derive(Debug, Clone, Copy)]
pub enum ParamKind {
    /// A real number in `[min, max]`; differentiable when `diff`.
    Float {
        min: f32,
        max: f32,
        default: f32,
        diff: bool,
    },
    /// A fixed integer in `[min, max]`.
    Int { min: i64, max: i64, default: i64 },
    /// One of a fixed list of names.
    Enum {
        choices: &'static [&'static str],
        default: usize,
    },
    /// An RGB triple in `[0, 1]`; differentiable when `diff`.
    Colour { default: [f32; 3], diff: bool },
    /// A list of keys `[position, value...]` of `width` numbers each, all in
    /// `[0, 1]`: positions are fixed, values differentiable.
    Keys {
        width: usize,
        default: &'static [&'static [f32]],
    },
    /// A fixed random seed.
    Seed,
}

/// One parameter of an op.
#[derive(Debug, Clone, Copy)]
pub struct ParamSpec {
    /// Name used in graph files.
    pub name: &'static str,
    /// Type, range, default.
    pub kind: ParamKind,
    /// One line for `materials ops` and the docs.
    pub doc: &'static str,
}

/// A parameter value, in the spec's order.
#[derive(Debug, Clone, PartialEq)]
pub enum ParamValue {
    Float(f32),
    Int(i64),
    Enum(usize),
    Colour([f32; 3]),
    Keys(Vec<Vec<f32>>),
    Seed(u64),
}

impl ParamValue {
    /// Floats this value occupies in the flat gradient layout.
    pub fn flat_len(&self) -> usize {
        match self {
            ParamValue::Float(_) => 1,
            ParamValue::Colour(_) => 3,
            ParamValue::Keys(keys) => keys.iter().map(Vec::len).sum(),
            _ => 0,
        }
    }

    /// Flat component `k` (see [`ParamValue::flat_len`]).
    pub fn flat(&self, k: usize) -> f32 {
        match self {
            ParamValue::Float(v) => *v,
            ParamValue::Colour(c) => c[k],
            ParamValue::Keys(keys) => {
                let w = keys[0].len();
                keys[k / w][k % w]
            }
            _ => 0.0,
        }
    }

    /// Sets flat component `k`.
    pub fn set_flat(&mut self, k: usize, v: f32) {
        match self {
            ParamValue::Float(x) => *x = v,
            ParamValue::Colour(c) => c[k] = v,
            ParamValue::Keys(keys) => {
                let w = keys[0].len();
                keys[k / w][k % w] = v;
            }
            _ => {}
        }
    }
}

/// Forward kernel: parameters, inputs (in slot order, `None` when an optional
/// slot is unconnected) and the output size.
pub type ForwardFn = fn(&P<'_>, &[Option<&Image>], usize) -> Image;

/// Adjoint kernel: given the forward's inputs, its output and the gradient of
/// the loss w.r.t. that output, adds parameter gradients into `g` and returns
/// the gradient w.r.t. each connected input.
pub type AdjointFn = fn(&P<'_>, &[Option<&Image>], &Image, &Image, &mut G) -> Vec<Option<Image>>;

/// A node kind.
#[derive(Debug)]
pub struct OpSpec {
    /// Name used in graph files (`op = "fbm"`).
    pub name: &'static str,
    /// One line of documentation.
    pub doc: &'static str,
    pub inputs: &'static [InputSpec],
    pub params: &'static [ParamSpec],
    pub output: OutKind,
    pub forward: ForwardFn,
    pub adjoint: AdjointFn,
}

impl OpSpec {
    /// Index of the parameter called `name`.
    pub fn param_index(&self, name: &str) -> Option<usize> {
        self.params.iter().position(|p| p.name == name)
    }

    /// The default value of every parameter, in order.
    pub fn defaults(&self) -> Vec<ParamValue> {
        self.params
            .iter()
            .map(|p| match &p.kind {
                ParamKind::Float { default, .. } => ParamValue::Float(*default),
                ParamKind::Int { default, .. } => ParamValue::Int(*default),
                ParamKind::Enum { default, .. } => ParamValue::Enum(*default),
                ParamKind::Colour { default, .. } => ParamValue::Colour(*default),
                ParamKind::Keys { default, .. } => {
                    ParamValue::Keys(default.iter().map(|k| k.to_vec()).collect())
                }
                ParamKind::Seed => ParamValue::Seed(0),
            })
            .collect()
    }
}

/// Read access to a node's parameter values by name, for kernels. Names are
/// checked against the spec by the kernel tests, so a miss is a programming
/// error, not a user error.
pub struct P<'a> {
    pub spec: &'static OpSpec,
    pub values: &'a [ParamValue],
}

impl P<'_> {
    fn get(&self, name: &str) -> &ParamValue {
        let i = self
            .spec
            .param_index(name)
            .unwrap_or_else(|| panic!("op `{}` has no param `{name}`", self.spec.name));
        &self.values[i]
    }

    pub fn f(&self, name: &str) -> f32 {
        match self.get(name) {
            ParamValue::Float(v) => *v,
            other => panic!("param `{name}` is {other:?}, not a float"),
        }
    }

    pub fn int(&self, name: &str) -> i64 {
        match self.get(name) {
            ParamValue::Int(v) => *v,
            other => panic!("param `{name}` is {other:?}, not an int"),
        }
    }

    pub fn choice(&self, name: &str) -> usize {
        match self.get(name) {
            ParamValue::Enum(v) => *v,
            other => panic!("param `{name}` is {other:?}, not an enum"),
        }
    }

    pub fn colour(&self, name: &str) -> [f32; 3] {
        match self.get(name) {
            ParamValue::Colour(v) => *v,
            other => panic!("param `{name}` is {other:?}, not a colour"),
        }
    }

    pub fn keys(&self, name: &str) -> &[Vec<f32>] {
        match self.get(name) {
            ParamValue::Keys(v) => v,
            other => panic!("param `{name}` is {other:?}, not keys"),
        }
    }

    /// A seed mixed with the op name and a stream label, so that octaves or
    /// tables of one node draw independent numbers.
    pub fn seed(&self, name: &str, stream: u64) -> u64 {
        let s = match self.get(name) {
            ParamValue::Seed(v) => *v,
            other => panic!("param `{name}` is {other:?}, not a seed"),
        };
        crate::util::derive_seed(&[
            b"material-op",
            self.spec.name.as_bytes(),
            &s.to_le_bytes(),
            &stream.to_le_bytes(),
        ])
    }
}

/// Parameter gradients of one node, in the flat layout of
/// [`ParamValue::flat_len`], accumulated in f64.
pub struct G {
    spec: &'static OpSpec,
    offsets: Vec<usize>,
    /// The gradient of every flat component.
    pub d: Vec<f64>,
}

impl G {
    /// Zero gradients for a node with these values.
    pub fn new(spec: &'static OpSpec, values: &[ParamValue]) -> Self {
        let mut offsets = Vec::with_capacity(values.len());
        let mut total = 0;
        for v in values {
            offsets.push(total);
            total += v.flat_len();
        }
        Self {
            spec,
            offsets,
            d: vec![0.0; total],
        }
    }

    /// Adds `v` to the gradient of float param `name`.
    pub fn add(&mut self, name: &str, v: f64) {
        self.add_at(name, 0, v);
    }

    /// Adds `v` to flat component `k` of param `name`.
    pub fn add_at(&mut self, name: &str, k: usize, v: f64) {
        let i = self
            .spec
            .param_index(name)
            .unwrap_or_else(|| panic!("op `{}` has no param `{name}`", self.spec.name));
        self.d[self.offsets[i] + k] += v;
    }

    /// Flat offset of param `i`.
    pub fn offset(&self, i: usize) -> usize {
        self.offsets[i]
    }
}

/// Every op, in the order `materials ops` lists them.
pub static OPS: &[&OpSpec] = &[
    &generators::UNIFORM,
    &generators::COLOUR,
    &generators::NOISE,
    &generators::FBM,
    &generators::CELLS,
    &generators::WHITE_NOISE,
    &patterns::BRICKS,
    &patterns::TILES,
    &patterns::STRIPES,
    &patterns::WEAVE,
    &patterns::LINEAR_GRADIENT,
    &patterns::RADIAL_GRADIENT,
    &filters::BLEND,
    &filters::LEVELS,
    &filters::GAMMA,
    &filters::CURVE,
    &filters::INVERT,
    &filters::GRADIENT_MAP,
    &filters::HSL,
    &filters::HISTOGRAM_SCAN,
    &filters::TO_GREY,
    &filters::TO_COLOUR,
    &spatial::BLUR,
    &spatial::WARP,
    &spatial::DIRECTIONAL_WARP,
    &spatial::TRANSFORM,
    &spatial::NORMAL,
];

/// The op called `name`.
pub fn find(name: &str) -> Option<&'static OpSpec> {
    OPS.iter().copied().find(|op| op.name == name)
}

/// Shorthand for the spec tables.
pub(crate) const fn float(
    name: &'static str,
    min: f32,
    max: f32,
    default: f32,
    doc: &'static str,
) -> ParamSpec {
    ParamSpec {
        name,
        kind: ParamKind::Float {
            min,
            max,
            default,
            diff: true,
        },
        doc,
    }
}

pub(crate) const fn int(
    name: &'static str,
    min: i64,
    max: i64,
    default: i64,
    doc: &'static str,
) -> ParamSpec {
    ParamSpec {
        name,
        kind: ParamKind::Int { min, max, default },
        doc,
    }
}

pub(crate) const fn choice(
    name: &'static str,
    choices: &'static [&'static str],
    doc: &'static str,
) -> ParamSpec {
    ParamSpec {
        name,
        kind: ParamKind::Enum {
            choices,
            default: 0,
        },
        doc,
    }
}

pub(crate) const SEED: ParamSpec = ParamSpec {
    name: "seed",
    kind: ParamKind::Seed,
    doc: "random seed",
};

pub(crate) const fn input(name: &'static str, kind: InKind) -> InputSpec {
    InputSpec {
        name,
        kind,
        optional: false,
    }
}

#[cfg(test)]
pub(crate) mod fd;
