//! `bedscan stages [TYPE] [--json]`: the stage types and their options, generated from the
//! JSON schema of the same config structs that parse the YAML (their doc comments are the
//! docs; there is no second copy).

use bedscan_pipeline::registry::StageType;
use serde_json::Value;

use crate::Failure;

pub const ABOUT: &str = "List stage types, or show one type's options (types, defaults, docs)";

#[derive(clap::Args)]
pub struct Args {
    /// Show only this stage type, with all its options.
    pub stage_type: Option<String>,
    /// Print the JSON schema of the options instead of text.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: Args) -> Result<(), Failure> {
    let registry = bedscan_stages::builtin_registry();
    let types: Vec<_> = match &args.stage_type {
        Some(name) => match registry.get(name) {
            Some(t) => vec![t.clone()],
            None => {
                let help = bedscan_pipeline::config::did_you_mean(name, registry.names())
                    .unwrap_or_else(|| format!("the types are: {}", registry.names().collect::<Vec<_>>().join(", ")));
                return Err(Failure::invalid(format!("unknown stage type `{name}`\n  help: {help}")));
            }
        },
        None => registry.types().cloned().collect(),
    };
    if args.json {
        let all: serde_json::Map<String, Value> =
            types.iter().map(|t| (t.name().to_string(), t.schema().to_value())).collect();
        outln!("{}", serde_json::to_string_pretty(&all).expect("schemas serialize"));
        return Ok(());
    }
    if types.is_empty() {
        outln!("no stage types registered");
    }
    for t in &types {
        out!("{}", describe(t.as_ref(), args.stage_type.is_some() || types.len() == 1));
    }
    Ok(())
}

/// The text for one stage type; `full` adds every option.
pub fn describe(t: &dyn StageType, full: bool) -> String {
    let mut out = format!("{:<16} {}\n", t.name(), t.summary());
    let schema = t.schema().to_value();
    let empty = serde_json::Map::new();
    let props = schema.get("properties").and_then(Value::as_object).unwrap_or(&empty);
    let required: Vec<&str> =
        schema.get("required").and_then(Value::as_array).map_or(vec![], |r| r.iter().filter_map(Value::as_str).collect());
    let defs = schema.get("$defs").or_else(|| schema.get("definitions"));
    if !full {
        let names: Vec<&str> = props.keys().map(String::as_str).collect();
        if !names.is_empty() {
            out += &format!("{:<16} options: {}\n", "", names.join(", "));
        }
        return out;
    }
    if let Some(d) = schema.get("description").and_then(Value::as_str) {
        out += &format!("\n{}\n", indent(d, 2));
    }
    out += "\n  options (plus the engine's `inputs:`, and `dump: PATH.las` on stages that output a cloud):\n";
    for (name, prop) in props {
        let ty = type_of(prop, defs);
        let req = if required.contains(&name.as_str()) { ", required".to_string() } else { String::new() };
        let default = prop.get("default").map(|d| format!(", default {d}")).unwrap_or_default();
        out += &format!("    {name} ({ty}{req}{default})\n");
        if let Some(d) = prop.get("description").and_then(Value::as_str) {
            out += &format!("{}\n", indent(d, 8));
        }
    }
    out + "\n"
}

fn indent(text: &str, n: usize) -> String {
    text.lines().map(|l| format!("{:n$}{l}", "")).collect::<Vec<_>>().join("\n")
}

/// A readable type for a property schema.
fn type_of(prop: &Value, defs: Option<&Value>) -> String {
    if let Some(r) = prop.get("$ref").and_then(Value::as_str) {
        let name = r.rsplit('/').next().unwrap_or(r);
        return match defs.and_then(|d| d.get(name)) {
            Some(def) => {
                let inner = type_of(def, defs);
                if inner == "any" {
                    name.to_string()
                } else {
                    inner
                }
            }
            None => name.to_string(),
        };
    }
    if let Some(values) = prop.get("enum").and_then(Value::as_array) {
        return values.iter().map(|v| v.to_string()).collect::<Vec<_>>().join(" | ");
    }
    if let Some(c) = prop.get("const") {
        return c.to_string();
    }
    for key in ["anyOf", "oneOf"] {
        if let Some(alts) = prop.get(key).and_then(Value::as_array) {
            return alts.iter().map(|a| type_of(a, defs)).collect::<Vec<_>>().join(" | ");
        }
    }
    let one = |t: &str| match t {
        "array" => format!("list of {}", prop.get("items").map_or("any".into(), |i| type_of(i, defs))),
        "object" => "map".to_string(),
        other => other.to_string(),
    };
    match prop.get("type") {
        Some(Value::String(t)) => one(t),
        Some(Value::Array(ts)) => ts.iter().filter_map(Value::as_str).map(one).collect::<Vec<_>>().join(" | "),
        _ => "any".into(),
    }
}
