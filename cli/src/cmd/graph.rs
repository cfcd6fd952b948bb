//! `bedscan graph PIPELINE.yaml [--format dot|mermaid] [--render OUT.svg|OUT.png]`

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
    /// Render the graph with Graphviz into this file (`.svg`, `.png` or `.pdf`) instead of
    /// printing it; needs `dot` on the PATH (`apt-get install graphviz`).
    #[arg(long, value_name = "FILE")]
    pub render: Option<std::path::PathBuf>,
}

pub fn run(args: Args) -> Result<(), Failure> {
    let plan = args.pipeline.plan(true)?;
    let text = match args.format {
        Format::Dot => bedscan_pipeline::plan::to_dot(&plan),
        Format::Mermaid => bedscan_pipeline::plan::to_mermaid(&plan),
    };
    match args.render {
        None => out!("{text}"),
        Some(out) => render_with_dot(&bedscan_pipeline::plan::to_dot(&plan), &out)?,
    }
    Ok(())
}

/// Pipes dot text through Graphviz into `out`, written atomically (dot writes a temporary
/// file beside it that is renamed into place only when dot succeeded).
fn render_with_dot(dot_text: &str, out: &std::path::Path) -> Result<(), Failure> {
    use std::io::Write;
    let format = match out.extension().and_then(|e| e.to_str()) {
        Some(ext @ ("svg" | "png" | "pdf")) => ext,
        _ => {
            return Err(Failure::invalid(format!(
                "--render {}: the file name must end in .svg, .png or .pdf",
                out.display()
            )))
        }
    };
    let dir = match out.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => std::path::Path::new("."),
    };
    let tmp = tempfile::Builder::new()
        .suffix(&format!(".{format}"))
        .tempfile_in(dir)
        .map_err(|e| Failure::run(format!("{}: cannot create a file there: {e}", dir.display())))?;
    let mut child = std::process::Command::new("dot")
        .arg(format!("-T{format}"))
        .arg("-o")
        .arg(tmp.path())
        .stdin(std::process::Stdio::piped())
        .spawn()
        .map_err(|e| {
            Failure::run(format!(
                "cannot run Graphviz `dot` ({e}): install it (`apt-get install graphviz`) or \
                 pipe `bedscan graph` into your own renderer"
            ))
        })?;
    if let Some(mut stdin) = child.stdin.take() {
        stdin
            .write_all(dot_text.as_bytes())
            .map_err(|e| Failure::run(format!("writing to dot: {e}")))?;
    }
    let status = child.wait().map_err(|e| Failure::run(format!("dot: {e}")))?;
    if !status.success() {
        return Err(Failure::run(format!("dot failed ({status})")));
    }
    tmp.persist(out)
        .map_err(|e| Failure::run(format!("{}: {}", out.display(), e.error)))?;
    eprintln!("wrote {}", out.display());
    Ok(())
}
