//! Material graph files: parsing and validation, evaluation to PBR maps, the
//! tape and its reverse pass, the normalised parameter vector, and writing a
//! graph back to TOML.
//!
//! A graph file (`materials/<category>/<name>.toml`) reads:
//!
//! ```toml
//! [material]
//! name = "oak_planks"
//! category = "wood"
//! description = "honey oak floor planks"
//!
//! [[node]]
//! id = "grain"
//! op = "fbm"
//! params = { scale = 2, scale_y = 24, octaves = 5, persistence = 0.55, seed = 3 }
//!
//! [[node]]
//! id = "colour"
//! op = "gradient_map"
//! inputs = { input = "grain" }
//! params = { keys = [[0.0, 0.35, 0.2, 0.1], [1.0, 0.7, 0.5, 0.3]] }
//!
//! [output]
//! basecolor = "colour"    # a node id, or a constant ([r, g, b] or a number)
//! normal = [0.5, 0.5, 1.0]
//! roughness = 0.6
//! metallic = 0.0
//! ```
//!
//! Parameters are written in their natural units; [`Graph::params`] exposes
//! the differentiable ones normalised to `[0, 1]` over their documented range
//! (as DiffMat does), named `node.param` (`node.param[k]` for components).

use super::image::Image;
use super::ops::{self, G, InKind, Kind, OpSpec, OutKind, P, ParamKind, ParamValue};
use rayon::prelude::*;
use serde::Deserialize;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Why a graph file was refused. Every message names the file and the node or
/// output at fault.
#[derive(Debug, thiserror::Error)]
pub enum GraphError {
    #[error("cannot read `{path}`: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("`{origin}`: {source}")]
    Toml {
        origin: String,
        source: Box<toml::de::Error>,
    },
    #[error("`{origin}`: node `{node}`: {problem}")]
    Node {
        origin: String,
        node: String,
        problem: Box<Problem>,
    },
    #[error("`{origin}`: output `{output}`: {problem}")]
    Output {
        origin: String,
        output: &'static str,
        problem: Box<Problem>,
    },
    #[error("`{origin}`: nodes {nodes} form a cycle")]
    Cycle { origin: String, nodes: String },
    #[error("graph `{name}` has {expected} parameters, got {got}")]
    ParamCount {
        name: String,
        expected: usize,
        got: usize,
    },
}

/// What is wrong with a node or output.
#[derive(Debug, thiserror::Error)]
pub enum Problem {
    #[error("unknown op `{op}` (known ops: {known})")]
    UnknownOp { op: String, known: String },
    #[error("op `{op}` has no param `{param}` (its params: {known})")]
    UnknownParam {
        op: &'static str,
        param: String,
        known: String,
    },
    #[error("param `{param}` = {value} is outside [{min}, {max}]")]
    OutOfRange {
        param: String,
        value: f64,
        min: f64,
        max: f64,
    },
    #[error("param `{param}` should be {expected}")]
    ParamType { param: String, expected: String },
    #[error("op `{op}` has no input `{slot}` (its inputs: {known})")]
    UnknownInput {
        op: &'static str,
        slot: String,
        known: String,
    },
    #[error("input `{slot}` is not connected")]
    MissingInput { slot: &'static str },
    #[error("input `{slot}` refers to `{target}`, which is not a node of this graph")]
    DanglingInput { slot: String, target: String },
    #[error("input `{slot}` needs a {expected} image, but `{target}` is {found}")]
    WrongKind {
        slot: String,
        expected: &'static str,
        target: String,
        found: &'static str,
    },
    #[error("the id is used by another node too")]
    Duplicate,
    #[error("needs {expected}")]
    BadOutput { expected: &'static str },
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct FileDoc {
    material: MetaDoc,
    #[serde(default)]
    node: Vec<NodeDoc>,
    output: OutputDoc,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct MetaDoc {
    name: String,
    category: String,
    #[serde(default)]
    description: String,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct NodeDoc {
    id: String,
    op: String,
    #[serde(default)]
    inputs: BTreeMap<String, String>,
    #[serde(default)]
    params: toml::Table,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct OutputDoc {
    basecolor: OutDoc,
    normal: OutDoc,
    roughness: OutDoc,
    metallic: OutDoc,
    height: Option<OutDoc>,
}

#[derive(Deserialize)]
#[serde(untagged)]
enum OutDoc {
    Node(String),
    Grey(f64),
    Colour([f64; 3]),
}

/// Name, category and description of a material.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct Meta {
    pub name: String,
    pub category: String,
    pub description: String,
}

#[derive(Debug, Clone)]
struct Node {
    id: String,
    spec: &'static OpSpec,
    values: Vec<ParamValue>,
    /// Node index per input slot.
    inputs: Vec<Option<usize>>,
    kind: Kind,
}

/// What an output map comes from.
#[derive(Debug, Clone, PartialEq)]
enum Source {
    Node(usize),
    Grey(f32),
    Colour([f32; 3]),
}

/// One differentiable scalar of the graph.
#[derive(Debug, Clone)]
pub struct ParamInfo {
    /// `node.param`, or `node.param[k]` for a component.
    pub name: String,
    /// The value that normalised 0 stands for.
    pub min: f32,
    /// The value that normalised 1 stands for.
    pub max: f32,
    node: usize,
    param: usize,
    comp: usize,
}

/// A validated material graph.
#[derive(Debug, Clone)]
pub struct Graph {
    pub meta: Meta,
    nodes: Vec<Node>,
    /// Evaluation order (topological).
    order: Vec<usize>,
    /// basecolor, normal, roughness, metallic, height.
    outputs: [Option<Source>; 5],
    params: Vec<ParamInfo>,
}

/// The PBR maps of a material at one resolution.
#[derive(Debug, Clone)]
pub struct Maps {
    pub size: usize,
    /// Base colour, RGB, sRGB-encoded values in `[0, 1]` (as painted; the
    /// renderers linearise it).
    pub basecolor: Image,
    /// Tangent-space unit normals (x across the image to the right, y up the
    /// image: OpenGL convention), components in `[-1, 1]`.
    pub normal: Image,
    /// Perceptual roughness in `[0, 1]` (GGX alpha = roughness^2).
    pub roughness: Image,
    /// Metalness in `[0, 1]`.
    pub metallic: Image,
    /// Height in `[0, 1]`, when the graph declares one.
    pub height: Option<Image>,
}

/// Gradients of a loss w.r.t. each map of [`Maps`] (same shapes); a `None`
/// height means no gradient there.
#[derive(Debug, Clone)]
pub struct MapGrads {
    pub basecolor: Image,
    pub normal: Image,
    pub roughness: Image,
    pub metallic: Image,
    pub height: Option<Image>,
}

impl MapGrads {
    /// All-zero gradients of maps of side `size`.
    pub fn zeros(size: usize) -> Self {
        Self {
            basecolor: Image::zeros(size, 3),
            normal: Image::zeros(size, 3),
            roughness: Image::zeros(size, 1),
            metallic: Image::zeros(size, 1),
            height: None,
        }
    }
}

/// Where the time of one node goes (see [`Graph::profile`]).
#[derive(Debug, Clone)]
pub struct NodeTime {
    pub id: String,
    pub op: &'static str,
    /// Seconds in the node's forward kernel.
    pub forward_s: f64,
    /// Seconds in its adjoint (0 when no gradient reached it).
    pub adjoint_s: f64,
}

/// The forward pass's images, kept for [`Graph::backward`].
#[derive(Debug)]
pub struct Tape {
    size: usize,
    images: Vec<Option<Image>>,
}

impl Tape {
    /// Side of the maps this tape was recorded at.
    pub fn size(&self) -> usize {
        self.size
    }
}

const OUTPUT_NAMES: [&str; 5] = ["basecolor", "normal", "roughness", "metallic", "height"];
const OUTPUT_KINDS: [Kind; 5] = [
    Kind::Colour,
    Kind::Colour,
    Kind::Grey,
    Kind::Grey,
    Kind::Grey,
];

impl Graph {
    /// Reads and validates a graph file.
    pub fn load(path: &Path) -> Result<Self, GraphError> {
        let text = std::fs::read_to_string(path).map_err(|source| GraphError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// Parses and validates graph text; `origin` names it in errors.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, GraphError> {
        let doc: FileDoc = toml::from_str(text).map_err(|source| GraphError::Toml {
            origin: origin.to_string(),
            source: Box::new(source),
        })?;
        let node_err = |node: &str, problem| GraphError::Node {
            origin: origin.to_string(),
            node: node.to_string(),
            problem: Box::new(problem),
        };
        let mut index = BTreeMap::new();
        for (i, n) in doc.node.iter().enumerate() {
            if index.insert(n.id.clone(), i).is_some() {
                return Err(node_err(&n.id, Problem::Duplicate));
            }
        }
        let mut nodes = Vec::with_capacity(doc.node.len());
        for n in &doc.node {
            let spec = ops::find(&n.op).ok_or_else(|| {
                node_err(
                    &n.id,
                    Problem::UnknownOp {
                        op: n.op.clone(),
                        known: ops::OPS
                            .iter()
                            .map(|o| o.name)
                            .collect::<Vec<_>>()
                            .join(", "),
                    },
                )
            })?;
            let values = parse_params(spec, &n.params).map_err(|p| node_err(&n.id, p))?;
            let mut inputs = vec![None; spec.inputs.len()];
            for (slot, target) in &n.inputs {
                let s = spec
                    .inputs
                    .iter()
                    .position(|i| i.name == slot)
                    .ok_or_else(|| {
                        node_err(
                            &n.id,
                            Problem::UnknownInput {
                                op: spec.name,
                                slot: slot.clone(),
                                known: names(spec.inputs.iter().map(|i| i.name)),
                            },
                        )
                    })?;
                let t = *index.get(target).ok_or_else(|| {
                    node_err(
                        &n.id,
                        Problem::DanglingInput {
                            slot: slot.clone(),
                            target: target.clone(),
                        },
                    )
                })?;
                inputs[s] = Some(t);
            }
            for (s, slot) in spec.inputs.iter().enumerate() {
                if inputs[s].is_none() && !slot.optional {
                    return Err(node_err(&n.id, Problem::MissingInput { slot: slot.name }));
                }
            }
            nodes.push(Node {
                id: n.id.clone(),
                spec,
                values,
                inputs,
                kind: Kind::Grey,
            });
        }
        let order = topo_order(&nodes).map_err(|cycle| GraphError::Cycle {
            origin: origin.to_string(),
            nodes: cycle
                .iter()
                .map(|&i| format!("`{}`", nodes[i].id))
                .collect::<Vec<_>>()
                .join(", "),
        })?;
        for &i in &order {
            let kind = infer_kind(&nodes, i).map_err(|p| node_err(&nodes[i].id, p))?;
            nodes[i].kind = kind;
        }
        let docs = [
            Some(&doc.output.basecolor),
            Some(&doc.output.normal),
            Some(&doc.output.roughness),
            Some(&doc.output.metallic),
            doc.output.height.as_ref(),
        ];
        let mut outputs: [Option<Source>; 5] = Default::default();
        for (k, d) in docs.iter().enumerate() {
            let Some(d) = d else { continue };
            let out_err = |problem| GraphError::Output {
                origin: origin.to_string(),
                output: OUTPUT_NAMES[k],
                problem: Box::new(problem),
            };
            let want = OUTPUT_KINDS[k];
            let expected = match want {
                Kind::Colour => "a colour node id or `[r, g, b]` in [0, 1]",
                Kind::Grey => "a grey node id or a number in [0, 1]",
            };
            let source = match (d, want) {
                (OutDoc::Node(id), _) => {
                    let i = *index.get(id).ok_or_else(|| {
                        out_err(Problem::DanglingInput {
                            slot: OUTPUT_NAMES[k].into(),
                            target: id.clone(),
                        })
                    })?;
                    if nodes[i].kind != want {
                        return Err(out_err(Problem::WrongKind {
                            slot: OUTPUT_NAMES[k].into(),
                            expected: want.name(),
                            target: id.clone(),
                            found: nodes[i].kind.name(),
                        }));
                    }
                    Source::Node(i)
                }
                (OutDoc::Grey(v), Kind::Grey) if (0.0..=1.0).contains(v) => Source::Grey(*v as f32),
                (OutDoc::Colour(c), Kind::Colour) if c.iter().all(|v| (0.0..=1.0).contains(v)) => {
                    Source::Colour(c.map(|v| v as f32))
                }
                _ => return Err(out_err(Problem::BadOutput { expected })),
            };
            outputs[k] = Some(source);
        }
        let params = collect_params(&nodes);
        Ok(Self {
            meta: Meta {
                name: doc.material.name,
                category: doc.material.category,
                description: doc.material.description,
            },
            nodes,
            order,
            outputs,
            params,
        })
    }

    /// Names and ranges of the differentiable parameters, in vector order.
    pub fn param_info(&self) -> &[ParamInfo] {
        &self.params
    }

    /// The differentiable parameters, normalised to `[0, 1]`.
    pub fn params(&self) -> Vec<f32> {
        self.params
            .iter()
            .map(|p| {
                let v = self.nodes[p.node].values[p.param].flat(p.comp);
                ((v - p.min) / (p.max - p.min)).clamp(0.0, 1.0)
            })
            .collect()
    }

    /// Sets the differentiable parameters from normalised values (clamped to
    /// `[0, 1]`).
    pub fn set_params(&mut self, values: &[f32]) -> Result<(), GraphError> {
        if values.len() != self.params.len() {
            return Err(GraphError::ParamCount {
                name: self.meta.name.clone(),
                expected: self.params.len(),
                got: values.len(),
            });
        }
        for (p, &t) in self.params.iter().zip(values) {
            // Clamped again: the interpolation can round just past `max`.
            let v = (p.min + (p.max - p.min) * t.clamp(0.0, 1.0))
                .max(p.min)
                .min(p.max);
            self.nodes[p.node].values[p.param].set_flat(p.comp, v);
        }
        Ok(())
    }

    /// Number of nodes (for picking the largest graph of a library).
    pub fn node_count(&self) -> usize {
        self.nodes.len()
    }

    /// Whether the graph declares a height output.
    pub fn has_height(&self) -> bool {
        self.outputs[4].is_some()
    }

    fn eval_node(&self, i: usize, images: &[Option<Image>], size: usize) -> Image {
        let node = &self.nodes[i];
        let ins: Vec<Option<&Image>> = node
            .inputs
            .iter()
            .map(|s| s.and_then(|t| images[t].as_ref()))
            .collect();
        (node.spec.forward)(
            &P {
                spec: node.spec,
                values: &node.values,
            },
            &ins,
            size,
        )
    }

    /// Nodes that some output depends on.
    fn live(&self) -> Vec<bool> {
        let mut live = vec![false; self.nodes.len()];
        for s in self.outputs.iter().flatten() {
            if let Source::Node(i) = s {
                live[*i] = true;
            }
        }
        for &i in self.order.iter().rev() {
            if live[i] {
                for t in self.nodes[i].inputs.iter().flatten() {
                    live[*t] = true;
                }
            }
        }
        live
    }

    /// Evaluates the maps at `size x size` (at least 1), freeing each
    /// intermediate image once its last consumer has run.
    pub fn evaluate(&self, size: usize) -> Maps {
        let size = size.max(1);
        let live = self.live();
        let mut uses = vec![0usize; self.nodes.len()];
        for (i, n) in self.nodes.iter().enumerate() {
            if live[i] {
                n.inputs.iter().flatten().for_each(|&t| uses[t] += 1);
            }
        }
        for s in self.outputs.iter().flatten() {
            if let Source::Node(i) = s {
                uses[*i] += 1;
            }
        }
        let mut images: Vec<Option<Image>> = vec![None; self.nodes.len()];
        for &i in &self.order {
            if !live[i] {
                continue;
            }
            images[i] = Some(self.eval_node(i, &images, size));
            for &t in self.nodes[i].inputs.iter().flatten() {
                uses[t] -= 1;
                if uses[t] == 0 {
                    images[t] = None;
                }
            }
        }
        self.maps_from(&images, size)
    }

    /// Evaluates the maps and keeps every intermediate image for
    /// [`Graph::backward`].
    pub fn evaluate_with_tape(&self, size: usize) -> (Maps, Tape) {
        self.evaluate_with_tape_timed(size, None)
    }

    /// [`Graph::evaluate_with_tape`], adding each node's forward time (in
    /// seconds) into `times` (indexed like the nodes) when given.
    fn evaluate_with_tape_timed(&self, size: usize, mut times: Option<&mut [f64]>) -> (Maps, Tape) {
        let size = size.max(1);
        let live = self.live();
        let mut images: Vec<Option<Image>> = vec![None; self.nodes.len()];
        for &i in &self.order {
            if live[i] {
                let t = std::time::Instant::now();
                images[i] = Some(self.eval_node(i, &images, size));
                if let Some(times) = times.as_deref_mut() {
                    times[i] += t.elapsed().as_secs_f64();
                }
            }
        }
        let maps = self.maps_from(&images, size);
        (maps, Tape { size, images })
    }

    /// Forward and adjoint time of every live node at the size of `grads`
    /// (the map gradients the adjoints start from), slowest forward first:
    /// where a bench's time goes.
    pub fn profile(&self, grads: &MapGrads) -> Vec<NodeTime> {
        let n = self.nodes.len();
        let (mut fwd, mut adj) = (vec![0.0; n], vec![0.0; n]);
        let (_, tape) = self.evaluate_with_tape_timed(grads.basecolor.n, Some(&mut fwd));
        self.backward_timed(&tape, grads, Some(&mut adj));
        let live = self.live();
        let mut out: Vec<NodeTime> = (0..n)
            .filter(|&i| live[i])
            .map(|i| NodeTime {
                id: self.nodes[i].id.clone(),
                op: self.nodes[i].spec.name,
                forward_s: fwd[i],
                adjoint_s: adj[i],
            })
            .collect();
        out.sort_by(|a, b| b.forward_s.total_cmp(&a.forward_s));
        out
    }

    fn source_image(&self, k: usize, images: &[Option<Image>], size: usize) -> Option<Image> {
        Some(match self.outputs[k].as_ref()? {
            Source::Node(i) => images[*i]
                .clone()
                .unwrap_or_else(|| Image::zeros(size, OUTPUT_KINDS[k].channels())),
            Source::Grey(v) => Image::filled(size, &[*v]),
            Source::Colour(c) => Image::filled(size, c),
        })
    }

    fn maps_from(&self, images: &[Option<Image>], size: usize) -> Maps {
        let get = |k| {
            self.source_image(k, images, size)
                .unwrap_or_else(|| Image::zeros(size, 1))
        };
        let mut normal = get(1);
        // In parallel, in chunks of whole triples (as the serial loop took
        // them, whatever the channel count): at 2048^2 a noticeable serial
        // step otherwise.
        normal.data.par_chunks_mut(3 * size).for_each(|r| {
            for px in r.chunks_mut(3) {
                let w = [2.0 * px[0] - 1.0, 2.0 * px[1] - 1.0, 2.0 * px[2] - 1.0];
                let l = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt().max(1e-6);
                px.iter_mut().zip(w).for_each(|(p, v)| *p = v / l);
            }
        });
        Maps {
            size,
            basecolor: get(0),
            normal,
            roughness: get(2),
            metallic: get(3),
            height: self.source_image(4, images, size),
        }
    }

    /// The gradient of a loss w.r.t. the normalised parameters, from its
    /// gradients w.r.t. the maps of the forward recorded in `tape`.
    pub fn backward(&self, tape: &Tape, grads: &MapGrads) -> Vec<f32> {
        self.backward_timed(tape, grads, None)
    }

    /// [`Graph::backward`], adding each node's adjoint time into `times`.
    fn backward_timed(
        &self,
        tape: &Tape,
        grads: &MapGrads,
        mut times: Option<&mut [f64]>,
    ) -> Vec<f32> {
        let n = self.nodes.len();
        let mut adj: Vec<Option<Image>> = vec![None; n];
        let add = |adj: &mut Vec<Option<Image>>, i: usize, g: Image| match &mut adj[i] {
            Some(a) => a.add_assign(&g),
            slot => *slot = Some(g),
        };
        let map_grads = [
            Some(&grads.basecolor),
            Some(&grads.normal),
            Some(&grads.roughness),
            Some(&grads.metallic),
            grads.height.as_ref(),
        ];
        for (k, g) in map_grads.iter().enumerate() {
            let (Some(g), Some(Source::Node(i))) = (g, &self.outputs[k]) else {
                continue;
            };
            let g = if k == 1 {
                let enc = tape.images[*i].as_ref().expect("output recorded");
                normal_decode_adjoint(enc, g)
            } else {
                (*g).clone()
            };
            add(&mut adj, *i, g);
        }
        let mut flat: Vec<Vec<f64>> = vec![Vec::new(); n];
        for &i in self.order.iter().rev() {
            let Some(d) = adj[i].take() else { continue };
            let started = std::time::Instant::now();
            let node = &self.nodes[i];
            let ins: Vec<Option<&Image>> = node
                .inputs
                .iter()
                .map(|s| s.and_then(|t| tape.images[t].as_ref()))
                .collect();
            let out = tape.images[i].as_ref().expect("live node recorded");
            let mut g = G::new(node.spec, &node.values);
            let p = P {
                spec: node.spec,
                values: &node.values,
            };
            let din = (node.spec.adjoint)(&p, &ins, out, &d, &mut g);
            for (slot, dg) in din.into_iter().enumerate() {
                if let (Some(dg), Some(t)) = (dg, node.inputs.get(slot).copied().flatten()) {
                    add(&mut adj, t, dg);
                }
            }
            flat[i] = g.d;
            if let Some(times) = times.as_deref_mut() {
                times[i] += started.elapsed().as_secs_f64();
            }
        }
        self.params
            .iter()
            .map(|p| {
                let node = &self.nodes[p.node];
                let off: usize = node.values[..p.param]
                    .iter()
                    .map(ParamValue::flat_len)
                    .sum();
                let d = flat[p.node].get(off + p.comp).copied().unwrap_or(0.0);
                (d * (p.max - p.min) as f64) as f32
            })
            .collect()
    }

    /// The graph as TOML with its current parameter values; loading it back
    /// gives the same graph (and the same maps).
    pub fn to_toml(&self) -> String {
        let mut s = String::new();
        let q = |t: &str| toml::Value::String(t.to_string()).to_string();
        let _ = writeln!(s, "[material]");
        let _ = writeln!(s, "name = {}", q(&self.meta.name));
        let _ = writeln!(s, "category = {}", q(&self.meta.category));
        let _ = writeln!(s, "description = {}", q(&self.meta.description));
        for node in &self.nodes {
            let _ = writeln!(
                s,
                "\n[[node]]\nid = {}\nop = {}",
                q(&node.id),
                q(node.spec.name)
            );
            let inputs: Vec<String> = node
                .spec
                .inputs
                .iter()
                .zip(&node.inputs)
                .filter_map(|(slot, t)| {
                    t.map(|t| format!("{} = {}", slot.name, q(&self.nodes[t].id)))
                })
                .collect();
            if !inputs.is_empty() {
                let _ = writeln!(s, "inputs = {{ {} }}", inputs.join(", "));
            }
            let params: Vec<String> = node
                .spec
                .params
                .iter()
                .zip(&node.values)
                .map(|(spec, v)| format!("{} = {}", spec.name, format_value(&spec.kind, v)))
                .collect();
            if !params.is_empty() {
                let _ = writeln!(s, "params = {{ {} }}", params.join(", "));
            }
        }
        let _ = writeln!(s, "\n[output]");
        for (k, o) in self.outputs.iter().enumerate() {
            let Some(o) = o else { continue };
            let v = match o {
                Source::Node(i) => q(&self.nodes[*i].id),
                Source::Grey(v) => float_str(*v),
                Source::Colour(c) => format!("[{}]", c.map(float_str).join(", ")),
            };
            let _ = writeln!(s, "{} = {v}", OUTPUT_NAMES[k]);
        }
        s
    }
}

/// Adjoint of the normal decoding `n = normalize(2c - 1)`.
fn normal_decode_adjoint(enc: &Image, g: &Image) -> Image {
    let mut out = Image::zeros(enc.n, 3);
    for ((o, c), d) in out
        .data
        .chunks_mut(3)
        .zip(enc.data.chunks(3))
        .zip(g.data.chunks(3))
    {
        let w = [2.0 * c[0] - 1.0, 2.0 * c[1] - 1.0, 2.0 * c[2] - 1.0];
        let l = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt().max(1e-6);
        let nv = w.map(|x| x / l);
        let dot = nv[0] * d[0] + nv[1] * d[1] + nv[2] * d[2];
        for k in 0..3 {
            o[k] = 2.0 * (d[k] - nv[k] * dot) / l;
        }
    }
    out
}

/// Shortest text that reads back as the same f32, always with a decimal point.
fn float_str(v: f32) -> String {
    let s = format!("{v}");
    if s.contains('.') || s.contains('e') || s.contains("inf") || s.contains("NaN") {
        s
    } else {
        format!("{s}.0")
    }
}

/// An f32 as the f64 of its shortest decimal, for messages.
fn shortest(x: f32) -> f64 {
    x.to_string().parse().unwrap_or(f64::from(x))
}

fn format_value(kind: &ParamKind, v: &ParamValue) -> String {
    match (kind, v) {
        (ParamKind::Enum { choices, .. }, ParamValue::Enum(i)) => {
            toml::Value::String(choices[*i].to_string()).to_string()
        }
        (_, ParamValue::Float(x)) => float_str(*x),
        (_, ParamValue::Int(x)) => x.to_string(),
        (_, ParamValue::Seed(x)) => x.to_string(),
        (_, ParamValue::Colour(c)) => format!("[{}]", c.map(float_str).join(", ")),
        (_, ParamValue::Keys(keys)) => format!(
            "[{}]",
            keys.iter()
                .map(|k| format!(
                    "[{}]",
                    k.iter()
                        .map(|x| float_str(*x))
                        .collect::<Vec<_>>()
                        .join(", ")
                ))
                .collect::<Vec<_>>()
                .join(", ")
        ),
        (_, ParamValue::Enum(i)) => i.to_string(),
    }
}

fn names<'a>(it: impl Iterator<Item = &'a str>) -> String {
    let v: Vec<String> = it.map(|n| format!("`{n}`")).collect();
    if v.is_empty() {
        "none".into()
    } else {
        v.join(", ")
    }
}

fn number(v: &toml::Value) -> Option<f64> {
    match v {
        toml::Value::Float(f) => Some(*f),
        toml::Value::Integer(i) => Some(*i as f64),
        _ => None,
    }
}

fn parse_params(spec: &'static OpSpec, table: &toml::Table) -> Result<Vec<ParamValue>, Problem> {
    let mut values = spec.defaults();
    for (name, v) in table {
        let i = spec
            .param_index(name)
            .ok_or_else(|| Problem::UnknownParam {
                op: spec.name,
                param: name.clone(),
                known: names(spec.params.iter().map(|p| p.name)),
            })?;
        let ty = |expected: &str| Problem::ParamType {
            param: name.clone(),
            expected: expected.to_string(),
        };
        let range = |value: f64, min: f64, max: f64| {
            if (min..=max).contains(&value) {
                Ok(())
            } else {
                Err(Problem::OutOfRange {
                    param: name.clone(),
                    value,
                    min,
                    max,
                })
            }
        };
        values[i] = match &spec.params[i].kind {
            ParamKind::Float { min, max, .. } => {
                let x = number(v).ok_or_else(|| ty("a number"))?;
                // Checked in f32, the params' type: a bound written as its
                // shortest decimal (`0.2`) reads back as an f64 just outside
                // the f32. Reported as written, against the bounds as their
                // shortest decimals (`0.1`, not `0.10000000149011612`).
                if !(*min..=*max).contains(&(x as f32)) {
                    return Err(Problem::OutOfRange {
                        param: name.clone(),
                        value: x,
                        min: shortest(*min),
                        max: shortest(*max),
                    });
                }
                ParamValue::Float(x as f32)
            }
            ParamKind::Int { min, max, .. } => {
                let x = v.as_integer().ok_or_else(|| ty("an integer"))?;
                range(x as f64, *min as f64, *max as f64)?;
                ParamValue::Int(x)
            }
            ParamKind::Enum { choices, .. } => {
                let expected = format!("one of {}", names(choices.iter().copied()));
                let s = v.as_str().ok_or_else(|| ty(&expected))?;
                ParamValue::Enum(
                    choices
                        .iter()
                        .position(|c| *c == s)
                        .ok_or_else(|| ty(&expected))?,
                )
            }
            ParamKind::Colour { .. } => {
                let expected = "`[r, g, b]` with each in [0, 1]";
                let arr = v
                    .as_array()
                    .filter(|a| a.len() == 3)
                    .ok_or_else(|| ty(expected))?;
                let mut c = [0.0f32; 3];
                for (k, x) in arr.iter().enumerate() {
                    let x = number(x).ok_or_else(|| ty(expected))?;
                    range(x, 0.0, 1.0)?;
                    c[k] = x as f32;
                }
                ParamValue::Colour(c)
            }
            ParamKind::Keys { width, .. } => {
                let expected = format!("a list of at least one key of {width} numbers in [0, 1]");
                let arr = v
                    .as_array()
                    .filter(|a| !a.is_empty())
                    .ok_or_else(|| ty(&expected))?;
                let mut keys = Vec::with_capacity(arr.len());
                for key in arr {
                    let k = key
                        .as_array()
                        .filter(|k| k.len() == *width)
                        .ok_or_else(|| ty(&expected))?;
                    let mut out = Vec::with_capacity(*width);
                    for x in k {
                        let x = number(x).ok_or_else(|| ty(&expected))?;
                        range(x, 0.0, 1.0)?;
                        out.push(x as f32);
                    }
                    keys.push(out);
                }
                keys.sort_by(|a, b| a[0].total_cmp(&b[0]));
                ParamValue::Keys(keys)
            }
            ParamKind::Seed => {
                let x = v
                    .as_integer()
                    .filter(|x| *x >= 0)
                    .ok_or_else(|| ty("a non-negative integer"))?;
                ParamValue::Seed(x as u64)
            }
        };
    }
    Ok(values)
}

/// Kahn's algorithm; on a cycle, returns the nodes left on it.
fn topo_order(nodes: &[Node]) -> Result<Vec<usize>, Vec<usize>> {
    let n = nodes.len();
    let mut indeg = vec![0usize; n];
    let mut users: Vec<Vec<usize>> = vec![Vec::new(); n];
    for (i, node) in nodes.iter().enumerate() {
        for &t in node.inputs.iter().flatten() {
            indeg[i] += 1;
            users[t].push(i);
        }
    }
    let mut ready: Vec<usize> = (0..n).filter(|&i| indeg[i] == 0).rev().collect();
    let mut order = Vec::with_capacity(n);
    while let Some(i) = ready.pop() {
        order.push(i);
        for &u in &users[i] {
            indeg[u] -= 1;
            if indeg[u] == 0 {
                ready.push(u);
            }
        }
    }
    if order.len() == n {
        Ok(order)
    } else {
        Err((0..n).filter(|&i| indeg[i] > 0).collect())
    }
}

fn infer_kind(nodes: &[Node], i: usize) -> Result<Kind, Problem> {
    let node = &nodes[i];
    let mut any: Option<(Kind, &str)> = None;
    for (slot, t) in node.spec.inputs.iter().zip(&node.inputs) {
        let Some(t) = t else { continue };
        let found = nodes[*t].kind;
        let wrong = |expected: Kind| Problem::WrongKind {
            slot: slot.name.to_string(),
            expected: expected.name(),
            target: nodes[*t].id.clone(),
            found: found.name(),
        };
        match slot.kind {
            InKind::Grey if found != Kind::Grey => return Err(wrong(Kind::Grey)),
            InKind::Colour if found != Kind::Colour => return Err(wrong(Kind::Colour)),
            InKind::Any => match any {
                Some((k, _)) if k != found => return Err(wrong(k)),
                None => any = Some((found, slot.name)),
                _ => {}
            },
            _ => {}
        }
    }
    Ok(match node.spec.output {
        OutKind::Grey => Kind::Grey,
        OutKind::Colour => Kind::Colour,
        OutKind::AsInput => any.map_or(Kind::Grey, |(k, _)| k),
    })
}

fn collect_params(nodes: &[Node]) -> Vec<ParamInfo> {
    let mut out = Vec::new();
    for (ni, node) in nodes.iter().enumerate() {
        for (pi, (spec, v)) in node.spec.params.iter().zip(&node.values).enumerate() {
            match (&spec.kind, v) {
                (
                    ParamKind::Float {
                        min,
                        max,
                        diff: true,
                        ..
                    },
                    _,
                ) => out.push(ParamInfo {
                    name: format!("{}.{}", node.id, spec.name),
                    min: *min,
                    max: *max,
                    node: ni,
                    param: pi,
                    comp: 0,
                }),
                (ParamKind::Colour { diff: true, .. }, _) => {
                    for k in 0..3 {
                        out.push(ParamInfo {
                            name: format!("{}.{}[{k}]", node.id, spec.name),
                            min: 0.0,
                            max: 1.0,
                            node: ni,
                            param: pi,
                            comp: k,
                        });
                    }
                }
                (ParamKind::Keys { width, .. }, ParamValue::Keys(keys)) => {
                    for (ki, _) in keys.iter().enumerate() {
                        for c in 1..*width {
                            out.push(ParamInfo {
                                name: format!("{}.{}[{}]", node.id, spec.name, ki * width + c),
                                min: 0.0,
                                max: 1.0,
                                node: ni,
                                param: pi,
                                comp: ki * width + c,
                            });
                        }
                    }
                }
                _ => {}
            }
        }
    }
    out
}
