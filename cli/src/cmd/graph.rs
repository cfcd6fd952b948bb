//! `bedscan graph PIPELINE.yaml [--format dot|mermaid]`

use crate::pipeline_args::PipelineArgs;
use crate::Failure;

pub const ABOUT: &str = "Print the pipeline's DAG for Graphviz (dot) or Mermaid";

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum Format {
    Dot,
    Mermaid,
}

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub pipeline: PipelineArgs,
    /// Output format.
    #[arg(long, value_enum, default_value = "dot")]
    pub format: Format,
}

pub fn run(args: Args) -> Result<(), Failure> {
    let plan = args.pipeline.plan(true)?;
    let text = match args.format {
        Format::Dot => bedscan_pipeline::plan::to_dot(&plan),
        Format::Mermaid => bedscan_pipeline::plan::to_mermaid(&plan),
    };
    print!("{text}");
    Ok(())
}
