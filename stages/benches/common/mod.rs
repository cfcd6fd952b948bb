//! Helpers shared by the benches.

/// CPU seconds (user + system, all threads) used by this process so far, from
/// /proc/self/stat (10 ms resolution). On a shared machine wall time mostly measures the
/// neighbours; CPU time divided by the cores used is what a run would take alone.
pub fn cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let fields: Vec<&str> = stat.rsplit(") ").next()?.split(' ').collect();
    let ticks: f64 = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}
