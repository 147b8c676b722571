//! The Stage trait, artefact types and the registry of stage kinds.
//!
//! A stage kind is a type implementing [`StageKind`]: a name, a version, a typed
//! params struct with documented defaults, declared inputs and outputs with
//! [`ArtifactType`]s, and `run`. The runner never sees the params type: it goes
//! through [`ErasedStage`], which every `StageKind` gets for free by being wrapped
//! in [`Kind`]. The list of kinds is explicit, in [`crate::stages::registry`]; the
//! `stages` command and the README's stage table are generated from it.
//!
//! A stage reads its inputs as read-only paths in the store and writes each
//! output under the path [`StageContext::output`] gives it; the runner hashes
//! what was written into the cache once `run` returns `Ok`. A stage never calls
//! another stage, and never writes anywhere else.

mod context;
mod params;

pub use context::{Item, ServiceHandle, StageContext, Usage};
pub use params::{NoParams, ParamDoc, Params};

use std::any::Any;
use std::collections::BTreeSet;
use std::marker::PhantomData;
use std::path::PathBuf;

use serde::Serialize;

use crate::services::ServiceConfig;

/// What an artefact is, so wiring errors are caught before anything runs.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, serde::Deserialize,
)]
#[serde(rename_all = "kebab-case")]
pub enum ArtifactType {
    /// A compact binary mesh (see `geometry`).
    Mesh,
    /// A JSON document.
    Json,
    /// One PNG image.
    Image,
    /// A folder of images (and possibly a JSON index).
    Images,
    /// Any folder.
    Dir,
    /// Any single file.
    File,
    /// Accepts any artefact (inputs only; the `command` kind uses it).
    Any,
}

impl ArtifactType {
    /// Whether an artefact of this type is stored as a folder.
    pub fn is_dir(self) -> bool {
        matches!(self, ArtifactType::Images | ArtifactType::Dir)
    }

    /// Whether an output of type `self` may feed an input declared as `input`.
    pub fn fits(self, input: ArtifactType) -> bool {
        self == input
            || input == ArtifactType::Any
            || (input == ArtifactType::File && !self.is_dir())
            || (input == ArtifactType::Dir && self.is_dir())
    }

    /// The name used in workflow files and docs.
    pub fn name(self) -> &'static str {
        match self {
            ArtifactType::Mesh => "mesh",
            ArtifactType::Json => "json",
            ArtifactType::Image => "image",
            ArtifactType::Images => "images",
            ArtifactType::Dir => "dir",
            ArtifactType::File => "file",
            ArtifactType::Any => "any",
        }
    }

    /// The type named `name` in a workflow file.
    pub fn from_name(name: &str) -> Option<Self> {
        [
            ArtifactType::Mesh,
            ArtifactType::Json,
            ArtifactType::Image,
            ArtifactType::Images,
            ArtifactType::Dir,
            ArtifactType::File,
        ]
        .into_iter()
        .find(|t| t.name() == name)
    }
}

/// A declared input or output.
#[derive(Debug, Clone, Serialize)]
pub struct Port {
    pub name: String,
    #[serde(rename = "type")]
    pub ty: ArtifactType,
    /// Optional inputs may be left unwired.
    pub optional: bool,
    pub doc: String,
}

impl Port {
    pub fn new(name: impl Into<String>, ty: ArtifactType, doc: impl Into<String>) -> Self {
        Self {
            name: name.into(),
            ty,
            optional: false,
            doc: doc.into(),
        }
    }

    /// The same port, allowed to stay unwired.
    pub fn optional(mut self) -> Self {
        self.optional = true;
        self
    }
}

/// Whether a stage runs once per item or once per workflow run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Scope {
    Item,
    Run,
}

/// Why a stage failed; the class goes into the ledger and the failure table.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ErrorClass {
    /// The item's data (a mesh, an image, a field) is bad.
    Input,
    /// A service call failed.
    Service,
    /// A command stage's program failed or timed out.
    Command,
    /// The run was interrupted.
    Cancelled,
    /// Writing to the store or the output folder failed.
    Io,
    /// A bug or an unexpected state.
    Internal,
}

/// A failed stage run: a class and a message naming what was wrong.
#[derive(Debug, Clone, thiserror::Error)]
#[error("{message}")]
pub struct StageError {
    pub class: ErrorClass,
    pub message: String,
}

impl StageError {
    pub fn new(class: ErrorClass, message: impl Into<String>) -> Self {
        Self {
            class,
            message: message.into(),
        }
    }

    pub fn input(message: impl Into<String>) -> Self {
        Self::new(ErrorClass::Input, message)
    }

    pub fn io(message: impl Into<String>) -> Self {
        Self::new(ErrorClass::Io, message)
    }

    pub fn internal(message: impl Into<String>) -> Self {
        Self::new(ErrorClass::Internal, message)
    }
}

/// What a kind needs to know about how it is wired, to validate its params.
pub struct Wiring<'a> {
    /// The names of the inputs the workflow wires to this stage.
    pub inputs: &'a BTreeSet<String>,
    /// Whether the workflow names a service for this stage.
    pub has_service: bool,
}

/// A stage kind. Implement this; register `Kind::<YourStage>::new()` in
/// [`crate::stages::registry`].
pub trait StageKind: Send + Sync + 'static {
    /// Typed params; unknown keys in a workflow are errors.
    type Params: Params;

    /// The kind name used in workflows, e.g. `mesh.load`.
    const KIND: &'static str;
    /// Bump when the outputs for the same inputs change: it is part of the key.
    const VERSION: u32;
    /// One paragraph for `texpro-flow stages` and the README.
    const DOC: &'static str;
    const SCOPE: Scope = Scope::Item;
    /// The service role this kind calls (`diffusion`, `matcher`, `agent`), if any.
    const SERVICE: Option<&'static str> = None;

    /// Declared inputs. Kinds that accept any inputs (`command`) return `None`.
    fn inputs(params: &Self::Params) -> Option<Vec<Port>>;

    /// Declared outputs.
    fn outputs(params: &Self::Params) -> Vec<Port>;

    /// Item fields the stage reads; their values go into the key.
    fn item_fields(_params: &Self::Params) -> Vec<String> {
        Vec::new()
    }

    /// Files outside the store the stage reads, as paths relative to the
    /// item's dataset root; their contents go into the key.
    fn external_files(_params: &Self::Params, _item: &Item) -> Result<Vec<PathBuf>, StageError> {
        Ok(Vec::new())
    }

    /// Outputs the runner copies to the workflow's `out/<item>/` folder.
    fn publish(_params: &Self::Params) -> Vec<String> {
        Vec::new()
    }

    /// Whether the stage reads the material library (with the workflow's
    /// material folders), given its service: then a digest of the library
    /// goes into the key, so that editing a material reruns it.
    fn reads_library(_params: &Self::Params, _service: Option<&ServiceConfig>) -> bool {
        false
    }

    /// Checks that go beyond the params' types (cross-field rules, wiring).
    fn validate(_params: &Self::Params, _wiring: &Wiring<'_>) -> Result<(), String> {
        Ok(())
    }

    /// Does the work.
    fn run(params: &Self::Params, ctx: &mut StageContext<'_>) -> Result<(), StageError>;
}

/// Parsed params behind a type-erased handle.
pub trait AnyParams: Send + Sync + std::fmt::Debug {
    fn as_any(&self) -> &dyn Any;
    /// The params with defaults filled in, as they go into the key.
    fn canonical(&self) -> serde_json::Value;
}

impl<P: Params> AnyParams for P {
    fn as_any(&self) -> &dyn Any {
        self
    }

    fn canonical(&self) -> serde_json::Value {
        serde_json::to_value(self).unwrap_or(serde_json::Value::Null)
    }
}

/// A params error with the serde path of the offending value.
#[derive(Debug)]
pub struct ParamsError {
    pub path: serde_path_to_error::Path,
    pub message: String,
}

/// The runner's view of a stage kind.
pub trait ErasedStage: Send + Sync {
    fn kind(&self) -> &'static str;
    fn version(&self) -> u32;
    fn doc(&self) -> &'static str;
    fn scope(&self) -> Scope;
    fn service_role(&self) -> Option<&'static str>;
    fn param_docs(&self) -> Vec<ParamDoc>;
    fn parse_params(&self, value: serde_json::Value) -> Result<Box<dyn AnyParams>, ParamsError>;
    fn inputs(&self, params: &dyn AnyParams) -> Option<Vec<Port>>;
    fn outputs(&self, params: &dyn AnyParams) -> Vec<Port>;
    fn item_fields(&self, params: &dyn AnyParams) -> Vec<String>;
    fn external_files(
        &self,
        params: &dyn AnyParams,
        item: &Item,
    ) -> Result<Vec<PathBuf>, StageError>;
    fn publish(&self, params: &dyn AnyParams) -> Vec<String>;
    fn reads_library(&self, params: &dyn AnyParams, service: Option<&ServiceConfig>) -> bool;
    fn validate(&self, params: &dyn AnyParams, wiring: &Wiring<'_>) -> Result<(), String>;
    fn run(&self, params: &dyn AnyParams, ctx: &mut StageContext<'_>) -> Result<(), StageError>;
}

/// Wraps a [`StageKind`] as an [`ErasedStage`].
pub struct Kind<S>(PhantomData<fn() -> S>);

impl<S> Kind<S> {
    #[allow(clippy::new_without_default)]
    pub fn new() -> Self {
        Self(PhantomData)
    }
}

impl<S: StageKind> Kind<S> {
    fn typed(params: &dyn AnyParams) -> &S::Params {
        params
            .as_any()
            .downcast_ref::<S::Params>()
            .expect("the runner passes each kind the params it parsed")
    }
}

impl<S: StageKind> ErasedStage for Kind<S> {
    fn kind(&self) -> &'static str {
        S::KIND
    }

    fn version(&self) -> u32 {
        S::VERSION
    }

    fn doc(&self) -> &'static str {
        S::DOC
    }

    fn scope(&self) -> Scope {
        S::SCOPE
    }

    fn service_role(&self) -> Option<&'static str> {
        S::SERVICE
    }

    fn param_docs(&self) -> Vec<ParamDoc> {
        S::Params::docs()
    }

    fn parse_params(&self, value: serde_json::Value) -> Result<Box<dyn AnyParams>, ParamsError> {
        let params: S::Params = serde_path_to_error::deserialize(value).map_err(|err| {
            let path = err.path().clone();
            ParamsError {
                path,
                message: err.into_inner().to_string(),
            }
        })?;
        Ok(Box::new(params))
    }

    fn inputs(&self, params: &dyn AnyParams) -> Option<Vec<Port>> {
        S::inputs(Self::typed(params))
    }

    fn outputs(&self, params: &dyn AnyParams) -> Vec<Port> {
        S::outputs(Self::typed(params))
    }

    fn item_fields(&self, params: &dyn AnyParams) -> Vec<String> {
        S::item_fields(Self::typed(params))
    }

    fn external_files(
        &self,
        params: &dyn AnyParams,
        item: &Item,
    ) -> Result<Vec<PathBuf>, StageError> {
        S::external_files(Self::typed(params), item)
    }

    fn publish(&self, params: &dyn AnyParams) -> Vec<String> {
        S::publish(Self::typed(params))
    }

    fn reads_library(&self, params: &dyn AnyParams, service: Option<&ServiceConfig>) -> bool {
        S::reads_library(Self::typed(params), service)
    }

    fn validate(&self, params: &dyn AnyParams, wiring: &Wiring<'_>) -> Result<(), String> {
        S::validate(Self::typed(params), wiring)
    }

    fn run(&self, params: &dyn AnyParams, ctx: &mut StageContext<'_>) -> Result<(), StageError> {
        S::run(Self::typed(params), ctx)
    }
}

/// The explicit list of stage kinds, refusing duplicates.
pub struct Registry {
    kinds: Vec<Box<dyn ErasedStage>>,
}

impl Registry {
    /// Builds a registry; two kinds with one name are a programming error.
    pub fn new(kinds: Vec<Box<dyn ErasedStage>>) -> Result<Self, String> {
        let mut seen = BTreeSet::new();
        for kind in &kinds {
            if !seen.insert(kind.kind()) {
                return Err(format!("stage kind `{}` is registered twice", kind.kind()));
            }
        }
        Ok(Self { kinds })
    }

    pub fn get(&self, name: &str) -> Option<&dyn ErasedStage> {
        self.kinds.iter().find(|k| k.kind() == name).map(|k| &**k)
    }

    pub fn kinds(&self) -> impl Iterator<Item = &dyn ErasedStage> {
        self.kinds.iter().map(|k| &**k)
    }

    pub fn names(&self) -> Vec<&'static str> {
        self.kinds.iter().map(|k| k.kind()).collect()
    }
}
