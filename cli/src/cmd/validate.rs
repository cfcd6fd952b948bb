//! `bedscan validate FILE.yaml [--set k=v]...`: a pipeline, or a station file (and every
//! truck pipeline it names, with the station's params), like `bedscan station --check`.

use std::path::Path;

use crate::cmd::station;
use crate::pipeline_args::PipelineArgs;
use crate::Failure;

pub const ABOUT: &str =
    "Check a pipeline or a station file without running it (exit code 2 on any error)";

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub pipeline: PipelineArgs,
}

pub fn run(args: Args) -> Result<(), Failure> {
    let file = &args.pipeline.pipeline;
    if is_station_file(file) {
        if !args.pipeline.sets.is_empty() {
            return Err(Failure::invalid(format!(
                "{}: is a station file: --set applies to pipelines; set a bay's params in the station file's `params:`",
                file.display()
            )));
        }
        let config = station::check(file)?;
        println!("{}", station::summary(file, &config));
        return Ok(());
    }
    let plan = args.pipeline.plan(true)?;
    outln!("{}: ok ({} stages)", file.display(), plan.stages.len());
    Ok(())
}

/// A station file names `trucks` and has no `stages`. Anything unreadable is left to the
/// pipeline loader, whose errors name the file and place.
fn is_station_file(path: &Path) -> bool {
    bedscan_pipeline::yaml::parse_file(path)
        .is_ok_and(|node| node.get("trucks").is_some() && node.get("stages").is_none())
}
