//! Arguments every pipeline subcommand takes (`PIPELINE.yaml`, `--set`).

use std::path::PathBuf;

use bedscan_pipeline::config::Pipeline;
use bedscan_pipeline::plan::Plan;

use crate::Failure;

#[derive(clap::Args)]
pub struct PipelineArgs {
    /// The pipeline file.
    pub pipeline: PathBuf,
    /// Override a param (`name=value`) or one stage option (`stage.option=value`).
    #[arg(long = "set", value_name = "K=V")]
    pub sets: Vec<String>,
}

impl PipelineArgs {
    /// Loads and checks the pipeline with the built-in stages; prints warnings on stderr.
    /// `validate_only` opens nothing costly (`bedscan validate`, `graph`).
    pub fn plan(&self, validate_only: bool) -> Result<Plan, Failure> {
        let registry = bedscan_stages::builtin_registry();
        let pipeline = Pipeline::load(&self.pipeline, &self.sets)?;
        let plan = if validate_only {
            pipeline.validate(&registry)?
        } else {
            pipeline.plan(&registry)?
        };
        for w in &plan.warnings {
            eprintln!("warning: {w}");
        }
        Ok(plan)
    }
}
