//! The stage registry: type name -> how to build a stage from its options.

use std::collections::BTreeMap;
use std::sync::Arc;

use crate::data::{Input, Output, Ports};
use crate::error::StageError;
use crate::stage::{BuildContext, RunContext, Stage};
use crate::stream::StreamingStage;
use crate::yaml::{DeError, Node};

/// A built stage, type-erased.
pub trait DynStage: Send + Sync {
    fn ports(&self) -> Ports;
    fn run(&self, input: &Input, ctx: &RunContext) -> Result<Output, StageError>;
    /// See [`Stage::streaming`].
    fn streaming(self: Arc<Self>, _ctx: &RunContext) -> Option<Box<dyn StreamingStage>> {
        None
    }
    /// See [`Stage::output_files`].
    fn output_files(&self) -> Vec<(std::path::PathBuf, String)> {
        vec![]
    }
}

impl<S: Stage> DynStage for S {
    fn ports(&self) -> Ports {
        Stage::ports(self)
    }
    fn run(&self, input: &Input, ctx: &RunContext) -> Result<Output, StageError> {
        Stage::run(self, input, ctx)
    }
    fn streaming(self: Arc<Self>, ctx: &RunContext) -> Option<Box<dyn StreamingStage>> {
        Stage::streaming(self, ctx)
    }
    fn output_files(&self) -> Vec<(std::path::PathBuf, String)> {
        Stage::output_files(self)
    }
}

/// Error while building a stage from its options.
#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    /// The options did not deserialize (unknown field, wrong type...), with the position of
    /// the offending YAML node.
    #[error("{0}")]
    Options(DeError),
    /// The stage refused the options.
    #[error(transparent)]
    Stage(#[from] StageError),
}

/// A registered stage type.
pub trait StageType: Send + Sync {
    fn name(&self) -> &'static str;
    fn summary(&self) -> &'static str;
    /// JSON schema of the options (docs, types, defaults) from the config struct.
    fn schema(&self) -> schemars::Schema;
    /// Builds the stage from its options (a YAML map that keeps positions, so option errors
    /// name their line:column).
    fn build(&self, options: &Node, ctx: &BuildContext) -> Result<Box<dyn DynStage>, BuildError>;
}

struct TypeOf<S>(std::marker::PhantomData<fn() -> S>);

impl<S: Stage> StageType for TypeOf<S> {
    fn name(&self) -> &'static str {
        S::TYPE
    }
    fn summary(&self) -> &'static str {
        S::SUMMARY
    }
    fn schema(&self) -> schemars::Schema {
        schemars::schema_for!(S::Config)
    }
    fn build(&self, options: &Node, ctx: &BuildContext) -> Result<Box<dyn DynStage>, BuildError> {
        let config: S::Config = crate::yaml::from_node(options).map_err(BuildError::Options)?;
        Ok(Box::new(S::new(config, ctx)?))
    }
}

/// All stage types a pipeline can name.
#[derive(Default, Clone)]
pub struct Registry {
    types: BTreeMap<&'static str, Arc<dyn StageType>>,
}

impl Registry {
    pub fn new() -> Self {
        Self::default()
    }

    /// Registers stage type `S`. Panics on a duplicate name (a programming error).
    pub fn register<S: Stage>(&mut self) -> &mut Self {
        let prev = self
            .types
            .insert(S::TYPE, Arc::new(TypeOf::<S>(std::marker::PhantomData)));
        assert!(prev.is_none(), "stage type `{}` registered twice", S::TYPE);
        self
    }

    pub fn get(&self, name: &str) -> Option<&Arc<dyn StageType>> {
        self.types.get(name)
    }

    pub fn names(&self) -> impl Iterator<Item = &'static str> + '_ {
        self.types.keys().copied()
    }

    /// Every stage type, sorted by name.
    pub fn types(&self) -> impl Iterator<Item = &Arc<dyn StageType>> + '_ {
        self.types.values()
    }
}
