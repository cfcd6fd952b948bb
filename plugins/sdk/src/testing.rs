//! Helpers for tests that load plugins: compile a C plugin with the system C compiler, and
//! find a Rust plugin that cargo built as a workspace `cdylib`.

use std::path::{Path, PathBuf};
use std::process::Command;

/// The directory holding `bedscan_plugin.h`.
pub fn include_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join("include")
}

/// The platform's file name for plugin `name`: `libbedscan_<name>.so` on Linux (the
/// convention the host uses to find `name:` on `BEDSCAN_PLUGIN_PATH`).
pub fn plugin_file_name(name: &str) -> String {
    format!(
        "{}bedscan_{name}{}",
        std::env::consts::DLL_PREFIX,
        std::env::consts::DLL_SUFFIX
    )
}

/// Compiles the C file `source` into the shared library `out_dir/<plugin_file_name(name)>`,
/// with `-D` for each of `defines`. Uses `$CC`, else `cc`. The error carries the compiler's
/// output.
pub fn build_c_plugin(
    source: &Path,
    name: &str,
    defines: &[&str],
    out_dir: &Path,
) -> Result<PathBuf, String> {
    let out = out_dir.join(plugin_file_name(name));
    let compiler = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    let mut cmd = Command::new(&compiler);
    cmd.args([
        "-std=c11", "-shared", "-fPIC", "-O1", "-Wall", "-Wextra", "-Werror",
    ])
    .arg("-I")
    .arg(include_dir())
    .arg("-o")
    .arg(&out)
    .arg(source);
    for d in defines {
        cmd.arg(format!("-D{d}"));
    }
    cmd.arg("-lm");
    let output = cmd
        .output()
        .map_err(|e| format!("cannot run the C compiler `{compiler}`: {e}"))?;
    if !output.status.success() {
        return Err(format!(
            "{compiler} failed on {}:\n{}",
            source.display(),
            String::from_utf8_lossy(&output.stderr)
        ));
    }
    Ok(out)
}

/// The shared library cargo built for the workspace cdylib crate with library name
/// `lib_name` (e.g. `bedscan_bands`), next to the running test executable: tests live in
/// `target/<profile>/deps/`, cdylibs in `target/<profile>/` (and `deps/`).
pub fn workspace_cdylib(lib_name: &str) -> Result<PathBuf, String> {
    let file = format!(
        "{}{lib_name}{}",
        std::env::consts::DLL_PREFIX,
        std::env::consts::DLL_SUFFIX
    );
    let exe = std::env::current_exe().map_err(|e| format!("current_exe: {e}"))?;
    let deps = exe.parent().ok_or("test executable has no directory")?;
    let candidates = [deps.join(&file), deps.join("..").join(&file)];
    candidates.iter().find(|p| p.is_file()).cloned().ok_or_else(|| {
        format!(
            "{file} not found next to {} (build it: it is a workspace member, `cargo test --workspace` builds it)",
            deps.display()
        )
    })
}
