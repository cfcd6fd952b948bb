//! `bedscan validate PIPELINE.yaml [--set k=v]...`


use crate::pipeline_args::PipelineArgs;
use crate::Failure;

pub const ABOUT: &str = "Check a pipeline without running it (exit code 2 on any error)";

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub pipeline: PipelineArgs,
}

pub fn run(args: Args) -> Result<(), Failure> {
    let plan = args.pipeline.plan(true)?;
    println!("{}: ok ({} stages)", args.pipeline.pipeline.display(), plan.stages.len());
    Ok(())
}
