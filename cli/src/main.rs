//! The `bedscan` command line (thin: parsing arguments, calling the crates, exit codes).

fn main() {
    let registry = bedscan_stages::builtin_registry();
    println!(
        "bedscan: {} stage types registered",
        registry.names().count()
    );
}
