//! Pipeline files: loading, `extends:`, `params:`, `--set` overrides and `${param}`
//! substitution. The result is a [`Pipeline`]: every stage's id, type, inputs, dump path and
//! options, each with the file:line:column it came from, ready for [`Pipeline::plan`].
//!
//! ```yaml
//! name: inspect
//! extends: ../base.yaml        # optional; path relative to this file
//! allow_env: false             # `${env.NAME}` only when true
//! params: { capture: data/capture.cola }
//! stages:
//!   decode: { type: decode_sick, file: "${capture}" }
//!   deskew: { type: deskew, inputs: [decode], dump: out/deskew.las }
//! ```

use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::yaml::{self, Mark, Node, Value};

/// Keys of a stage that the engine reads; everything else is the stage's options.
pub const ENGINE_KEYS: &[&str] = &["type", "inputs", "dump"];
const TOP_KEYS: &[&str] = &[
    "name",
    "description",
    "extends",
    "allow_env",
    "params",
    "stages",
];
/// Built-in params that every pipeline has.
pub const BUILTIN_PARAMS: &[&str] = &["pipeline_dir"];

/// One configuration problem, with where it is and what to do about it.
#[derive(Clone, Debug)]
pub struct ConfigError {
    /// Where (file:line:column); `None` only for problems with no place in a file.
    pub mark: Option<Mark>,
    /// The stage the problem belongs to, if any.
    pub stage: Option<String>,
    pub message: String,
    /// What the user can do ("did you mean ...", "add ... to params").
    pub help: Option<String>,
}

impl ConfigError {
    pub fn new(mark: &Mark, message: impl Into<String>) -> Self {
        ConfigError {
            mark: Some(mark.clone()),
            stage: None,
            message: message.into(),
            help: None,
        }
    }
    pub fn stage(mut self, id: &str) -> Self {
        self.stage = Some(id.to_string());
        self
    }
    pub fn help(mut self, help: impl Into<String>) -> Self {
        self.help = Some(help.into());
        self
    }
    /// `(line, column)` of the problem (tests).
    pub fn line_col(&self) -> Option<(usize, usize)> {
        self.mark.as_ref().map(|m| (m.line, m.col))
    }
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if let Some(m) = &self.mark {
            write!(f, "{m}: ")?;
        }
        if let Some(s) = &self.stage {
            write!(f, "stage `{s}`: ")?;
        }
        f.write_str(&self.message)?;
        if let Some(h) = &self.help {
            write!(f, "\n  help: {h}")?;
        }
        Ok(())
    }
}

/// Every problem found (validation reports all of them, not just the first).
#[derive(Clone, Debug)]
pub struct ConfigErrors(pub Vec<ConfigError>);

impl fmt::Display for ConfigErrors {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, e) in self.0.iter().enumerate() {
            if i > 0 {
                writeln!(f)?;
            }
            write!(f, "error: {e}")?;
        }
        Ok(())
    }
}

impl std::error::Error for ConfigErrors {}

impl From<ConfigError> for ConfigErrors {
    fn from(e: ConfigError) -> Self {
        ConfigErrors(vec![e])
    }
}

/// A stage as written in the pipeline (after `extends`, `--set` and substitution).
#[derive(Clone, Debug)]
pub struct StageSpec {
    pub id: String,
    /// Where the stage's id is written.
    pub mark: Mark,
    pub type_name: String,
    pub type_mark: Mark,
    /// Upstream stage ids with their positions, in order.
    pub inputs: Vec<(String, Mark)>,
    /// LAS/LAZ dump path of the stage's cloud.
    pub dump: Option<(PathBuf, Mark)>,
    /// The stage's own options (a map without `type`, `inputs`, `dump`).
    pub options: Node,
    /// Options whose value is exactly `${param}`: (option, param), so that an error about
    /// an option can say which pipeline param the user sets.
    pub option_params: Vec<(String, String)>,
}

impl StageSpec {
    /// Where option `name` is written (its key), or the stage id.
    pub fn option_mark(&self, name: &str) -> Mark {
        self.options
            .as_map()
            .and_then(|m| m.iter().rev().find(|(k, _)| k.as_str() == Some(name)))
            .map_or_else(|| self.mark.clone(), |(k, _)| k.mark.clone())
    }

    /// For an error about `option` (and the other options the message names in backticks):
    /// the pipeline params that set them, as `--set NAME=...` ("option `encoder_log` is the
    /// param `encoder`: --set encoder=..."). `None` when no named option comes from a param.
    pub fn param_help(&self, option: &str, message: &str) -> Option<String> {
        let named = |o: &str| o == option || message.contains(&format!("`{o}`"));
        let sets: Vec<String> = self
            .option_params
            .iter()
            .filter(|(o, _)| named(o))
            .map(|(o, p)| match o == p {
                true => format!("--set {p}=..."),
                false => format!("--set {p}=... (option `{o}`)"),
            })
            .collect();
        (!sets.is_empty()).then(|| format!("set them as pipeline params: {}", sets.join(", ")))
    }
}

/// A loaded pipeline file.
#[derive(Clone, Debug)]
pub struct Pipeline {
    pub name: String,
    pub description: String,
    /// The top pipeline file.
    pub file: PathBuf,
    /// Every param with its final value (defaults, then `--set`), in file order.
    pub params: Vec<(String, Node)>,
    /// Stages in file order (a base's stages first).
    pub stages: Vec<StageSpec>,
}

/// What a file says before merging and substitution.
struct Raw {
    name: Option<String>,
    description: Option<String>,
    allow_env: Option<bool>,
    params: Vec<(String, Node)>,
    /// Where this file writes each of its params' names (for errors about a name).
    param_keys: Vec<(String, Mark)>,
    /// id, where the id is written, the stage's map.
    stages: Vec<(String, Mark, Node)>,
}

impl Pipeline {
    /// Loads `path` with its `extends:` chain and applies `overrides` (`name=value` for a
    /// param, `stage.option=value` for one stage option; values are YAML scalars/flow).
    pub fn load(path: &Path, overrides: &[String]) -> Result<Pipeline, ConfigErrors> {
        let mut chain = vec![];
        let mut raw = load_raw(path, &mut chain)?;
        let mut errors = vec![];
        for o in overrides {
            if let Err(e) = apply_override(&mut raw, o) {
                errors.push(e);
            }
        }
        if !errors.is_empty() {
            return Err(ConfigErrors(errors));
        }
        let dir = path
            .parent()
            .filter(|d| !d.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        let file_mark = Mark::new(&Arc::from(path.display().to_string()), 1, 1);
        let builtins = vec![(
            "pipeline_dir".to_string(),
            Node::new(
                Value::Str {
                    text: dir.display().to_string(),
                    plain: false,
                },
                file_mark,
            ),
        )];
        let subst = Substitution::new(builtins, &raw.params, raw.allow_env.unwrap_or(false))?;
        let mut stages = vec![];
        for (id, mark, node) in &raw.stages {
            match stage_spec(id, mark, node, &subst) {
                Ok(s) => stages.push(s),
                Err(mut e) => errors.append(&mut e),
            }
        }
        if !errors.is_empty() {
            return Err(ConfigErrors(errors));
        }
        let name = raw.name.unwrap_or_else(|| {
            path.file_stem()
                .map_or("pipeline".into(), |s| s.to_string_lossy().into_owned())
        });
        Ok(Pipeline {
            name,
            description: raw.description.unwrap_or_default(),
            file: path.to_path_buf(),
            params: subst
                .params
                .into_iter()
                .filter(|(k, _)| !BUILTIN_PARAMS.contains(&k.as_str()))
                .collect(),
            stages,
        })
    }

    /// The stage with id `id`.
    pub fn stage(&self, id: &str) -> Option<&StageSpec> {
        self.stages.iter().find(|s| s.id == id)
    }

    /// The params as JSON (for report.json).
    pub fn params_json(&self) -> serde_json::Value {
        serde_json::Value::Object(
            self.params
                .iter()
                .map(|(k, v)| (k.clone(), v.to_json()))
                .collect(),
        )
    }
}

/// `candidates` closest to `name`, for "did you mean".
pub fn did_you_mean<'a>(
    name: &str,
    candidates: impl IntoIterator<Item = &'a str>,
) -> Option<String> {
    candidates
        .into_iter()
        .map(|c| (strsim::jaro_winkler(name, c), c))
        .filter(|(score, _)| *score > 0.75)
        .max_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(_, c)| format!("did you mean `{c}`?"))
}

fn load_raw(path: &Path, chain: &mut Vec<PathBuf>) -> Result<Raw, ConfigErrors> {
    let canonical = path.canonicalize().unwrap_or_else(|_| path.to_path_buf());
    let root = yaml::parse_file(path).map_err(|e| ConfigError::new(&e.mark, e.message))?;
    if chain.contains(&canonical) {
        return Err(
            ConfigError::new(&root.mark, "`extends:` chain loops back to this file").into(),
        );
    }
    chain.push(canonical);
    let Some(top) = root.as_map() else {
        let msg = format!(
            "a pipeline file is a map (name, params, stages), found {}",
            root.kind()
        );
        return Err(ConfigError::new(&root.mark, msg).into());
    };
    let mut errors = vec![];
    let mut raw = Raw {
        name: None,
        description: None,
        allow_env: None,
        params: vec![],
        param_keys: vec![],
        stages: vec![],
    };
    let mut base = None;
    check_duplicates(top, "key", None, &mut errors);
    for (k, v) in top {
        let key = k.scalar_text().unwrap_or_default();
        match key.as_str() {
            "name" | "description" => match v.scalar_text() {
                Some(text) if !matches!(v.value, Value::Null) => {
                    if key == "name" {
                        raw.name = Some(text)
                    } else {
                        raw.description = Some(text)
                    }
                }
                _ => errors.push(ConfigError::new(
                    &v.mark,
                    format!("`{key}` must be a string"),
                )),
            },
            "allow_env" => match v.value {
                Value::Bool(b) => raw.allow_env = Some(b),
                _ => errors.push(ConfigError::new(
                    &v.mark,
                    "`allow_env` must be true or false",
                )),
            },
            "extends" => match v.as_str() {
                Some(rel) => {
                    let dir = path.parent().unwrap_or(Path::new("."));
                    let base_path = dir.join(rel);
                    if !base_path.is_file() {
                        errors.push(
                            ConfigError::new(
                                &v.mark,
                                format!("base pipeline {} not found", base_path.display()),
                            )
                            .help("`extends:` is relative to the file that says it"),
                        );
                    } else {
                        base = Some(base_path);
                    }
                }
                None => errors.push(ConfigError::new(&v.mark, "`extends` must be a path")),
            },
            "params" => match &v.value {
                Value::Map(m) => {
                    check_duplicates(m, "param", None, &mut errors);
                    for (pk, pv) in m {
                        let name = pk.scalar_text().unwrap_or_default();
                        if BUILTIN_PARAMS.contains(&name.as_str()) {
                            errors.push(ConfigError::new(
                                &pk.mark,
                                format!("`{name}` is a built-in param and cannot be set"),
                            ));
                        }
                        raw.param_keys.push((name.clone(), pk.mark.clone()));
                        raw.params.push((name, pv.clone()));
                    }
                }
                Value::Null => {}
                _ => errors.push(ConfigError::new(
                    &v.mark,
                    "`params` must be a map of name: default",
                )),
            },
            "stages" => match &v.value {
                Value::Map(m) => {
                    check_duplicates(m, "stage id", Some("stage ids must be unique"), &mut errors);
                    for (sk, sv) in m {
                        let id = sk.scalar_text().unwrap_or_default();
                        match sv.value {
                            Value::Map(_) => raw.stages.push((id, sk.mark.clone(), sv.clone())),
                            _ => errors.push(
                                ConfigError::new(
                                    &sv.mark,
                                    format!("a stage is a map with a `type`, found {}", sv.kind()),
                                )
                                .stage(&id),
                            ),
                        }
                    }
                }
                Value::Null => {}
                _ => errors.push(ConfigError::new(
                    &v.mark,
                    "`stages` must be a map of id: stage",
                )),
            },
            _ => {
                let mut e =
                    ConfigError::new(&k.mark, format!("unknown key `{key}` in a pipeline file"));
                e.help = did_you_mean(&key, TOP_KEYS.iter().copied())
                    .or_else(|| Some(format!("the keys are: {}", TOP_KEYS.join(", "))));
                errors.push(e);
            }
        }
    }
    if !errors.is_empty() {
        return Err(ConfigErrors(errors));
    }
    match base {
        Some(base_path) => {
            let base = load_raw(&base_path, chain)?;
            check_against_base(&raw, &base, &base_path)?;
            Ok(merge(base, raw))
        }
        None => Ok(raw),
    }
}

/// A derived file may only name what its base has, or add something whole: a param the
/// base lacks must be used somewhere (`${name}`), a stage the base lacks must have a `type`.
/// Otherwise it is a typo that would silently leave the base's value in place.
fn check_against_base(child: &Raw, base: &Raw, base_path: &Path) -> Result<(), ConfigErrors> {
    let mut errors = vec![];
    let base_params: Vec<&str> = base.params.iter().map(|(n, _)| n.as_str()).collect();
    let every_node = || {
        base.params
            .iter()
            .chain(&child.params)
            .map(|(_, n)| n)
            .chain(base.stages.iter().chain(&child.stages).map(|(_, _, n)| n))
    };
    for (name, mark) in &child.param_keys {
        if base_params.contains(&name.as_str()) {
            continue;
        }
        let reference = format!("${{{name}}}");
        if every_node().any(|n| mentions(n, &reference)) {
            continue;
        }
        errors.push(
            ConfigError::new(
                mark,
                format!(
                    "unknown param `{name}`: the base pipeline {} has no such param and no stage uses it",
                    base_path.display()
                ),
            )
            .help(did_you_mean(name, base_params.iter().copied()).unwrap_or_else(|| {
                format!("the base's params are: {}", base_params.join(", "))
            })),
        );
    }
    let base_ids: Vec<&str> = base.stages.iter().map(|(id, _, _)| id.as_str()).collect();
    for (id, mark, node) in &child.stages {
        if base_ids.contains(&id.as_str()) || node.get("type").is_some() {
            continue;
        }
        let hint =
            "(a stage that overrides options needs an id of the base; a new stage needs a `type`)";
        errors.push(
            ConfigError::new(
                mark,
                format!(
                    "no stage of id `{id}` in the base pipeline {}",
                    base_path.display()
                ),
            )
            .stage(id)
            .help(match did_you_mean(id, base_ids.iter().copied()) {
                Some(dym) => format!("{dym} {hint}"),
                None => format!("the base's stages are: {} {hint}", base_ids.join(", ")),
            }),
        );
    }
    if errors.is_empty() {
        Ok(())
    } else {
        Err(ConfigErrors(errors))
    }
}

/// Whether any string inside `node` contains `needle`.
fn mentions(node: &Node, needle: &str) -> bool {
    match &node.value {
        Value::Str { text, .. } => text.contains(needle),
        Value::Seq(items) => items.iter().any(|n| mentions(n, needle)),
        Value::Map(items) => items
            .iter()
            .any(|(k, v)| mentions(k, needle) || mentions(v, needle)),
        _ => false,
    }
}

fn check_duplicates(
    map: &[(Node, Node)],
    what: &str,
    help: Option<&str>,
    errors: &mut Vec<ConfigError>,
) {
    // Linear: a pipeline may have many thousands of stages.
    let mut seen: std::collections::HashMap<Option<String>, &Node> = Default::default();
    for (k, _) in map {
        let key = k.scalar_text();
        if let Some(first) = seen.get(&key).copied() {
            let key = key.unwrap_or_default();
            let mut e = ConfigError::new(
                &k.mark,
                format!(
                    "duplicate {what} `{key}` (first at line {})",
                    first.mark.line
                ),
            );
            if what == "stage id" {
                e = e.stage(&key);
            }
            e.help = help.map(str::to_string);
            errors.push(e);
        } else {
            seen.insert(key, k);
        }
    }
}

/// `child` on top of `base`: params and top keys replace, stage options merge key by key.
fn merge(mut base: Raw, child: Raw) -> Raw {
    base.name = child.name.or(base.name);
    base.description = child.description.or(base.description);
    base.allow_env = child.allow_env.or(base.allow_env);
    for (name, value) in child.params {
        match base.params.iter_mut().find(|(n, _)| *n == name) {
            Some(slot) => slot.1 = value,
            None => base.params.push((name, value)),
        }
    }
    for (id, mark, node) in child.stages {
        match base.stages.iter_mut().find(|(i, _, _)| *i == id) {
            Some((_, _, base_node)) => merge_map(base_node, node),
            None => base.stages.push((id, mark, node)),
        }
    }
    base
}

/// Sets every key of `over` in `into` (both maps), replacing values key by key.
fn merge_map(into: &mut Node, over: Node) {
    let (Value::Map(items), Value::Map(over)) = (&mut into.value, over.value) else {
        return;
    };
    for (k, v) in over {
        match items
            .iter_mut()
            .find(|(ik, _)| ik.scalar_text() == k.scalar_text())
        {
            Some(slot) => *slot = (k, v),
            None => items.push((k, v)),
        }
    }
}

fn apply_override(raw: &mut Raw, text: &str) -> Result<(), ConfigError> {
    let file: Arc<str> = Arc::from(format!("--set {text}"));
    let here = Mark::new(&file, 1, 1);
    let Some((key, value)) = text.split_once('=') else {
        return Err(ConfigError::new(
            &here,
            "expected `--set name=value` or `--set stage.option=value`",
        ));
    };
    let value = if value.is_empty() {
        // An empty value is the empty string ("not given"), not null.
        Node::new(
            Value::Str {
                text: String::new(),
                plain: false,
            },
            here.clone(),
        )
    } else {
        let mut node = yaml::parse(value, &file).map_err(|e| ConfigError::new(&here, e.message))?;
        node.mark = here.clone();
        node
    };
    match key.split_once('.') {
        None => match raw.params.iter_mut().find(|(n, _)| n == key) {
            Some(slot) => {
                slot.1 = value;
                Ok(())
            }
            None => {
                let names: Vec<&str> = raw.params.iter().map(|(n, _)| n.as_str()).collect();
                Err(
                    ConfigError::new(&here, format!("unknown param `{key}`")).help(
                        did_you_mean(key, names.iter().copied())
                            .unwrap_or_else(|| format!("the params are: {}", names.join(", "))),
                    ),
                )
            }
        },
        Some((stage, option)) => {
            let Some((_, _, node)) = raw.stages.iter_mut().find(|(id, _, _)| id == stage) else {
                let ids: Vec<&str> = raw.stages.iter().map(|(i, _, _)| i.as_str()).collect();
                return Err(ConfigError::new(
                    &here,
                    format!("no stage `{stage}` to set `{option}` on"),
                )
                .help(
                    did_you_mean(stage, ids)
                        .unwrap_or_else(|| "use a stage id of the pipeline".into()),
                ));
            };
            let key = Node::new(
                Value::Str {
                    text: option.to_string(),
                    plain: true,
                },
                here,
            );
            merge_map(
                node,
                Node::new(Value::Map(vec![(key, value)]), node.mark.clone()),
            );
            Ok(())
        }
    }
}

/// Resolves `${name}` against params (which may use other params and built-ins).
struct Substitution {
    params: Vec<(String, Node)>,
    allow_env: bool,
}

impl Substitution {
    fn new(
        builtins: Vec<(String, Node)>,
        params: &[(String, Node)],
        allow_env: bool,
    ) -> Result<Self, ConfigErrors> {
        let mut done = Substitution {
            params: builtins,
            allow_env,
        };
        let mut errors = vec![];
        // Params may refer to params defined before them (and to built-ins).
        for (name, value) in params {
            match done.node(value) {
                Ok(v) => done.params.push((name.clone(), v)),
                Err(e) => errors.push(e),
            }
        }
        if errors.is_empty() {
            Ok(done)
        } else {
            Err(ConfigErrors(errors))
        }
    }

    fn lookup(&self, name: &str, mark: &Mark) -> Result<Node, ConfigError> {
        if let Some(var) = name.strip_prefix("env.") {
            if !self.allow_env {
                return Err(ConfigError::new(
                    mark,
                    format!("`${{{name}}}`: environment variables are not interpolated"),
                )
                .help("add `allow_env: true` at the top of the pipeline to allow `${env.NAME}`"));
            }
            let text = std::env::var(var).map_err(|_| {
                ConfigError::new(mark, format!("environment variable `{var}` is not set"))
            })?;
            return Ok(Node::new(Value::Str { text, plain: false }, mark.clone()));
        }
        match self.params.iter().rev().find(|(n, _)| n == name) {
            Some((_, v)) => Ok(v.clone()),
            None => {
                let names = self.params.iter().map(|(n, _)| n.as_str());
                Err(
                    ConfigError::new(mark, format!("undefined param `${{{name}}}`")).help(
                        did_you_mean(name, names)
                            .unwrap_or_else(|| format!("add `{name}:` to `params:`")),
                    ),
                )
            }
        }
    }

    /// Substitutes inside a node (recursively). The node keeps its own position.
    fn node(&self, node: &Node) -> Result<Node, ConfigError> {
        let value = match &node.value {
            Value::Str { text, plain } if text.contains('$') => {
                if let Some(name) = whole_reference(text) {
                    let found = self.lookup(name, &node.mark)?;
                    return Ok(Node::new(found.value, node.mark.clone()));
                }
                Value::Str {
                    text: self.text(text, &node.mark)?,
                    plain: *plain,
                }
            }
            Value::Seq(items) => Value::Seq(
                items
                    .iter()
                    .map(|n| self.node(n))
                    .collect::<Result<_, _>>()?,
            ),
            Value::Map(items) => Value::Map(
                items
                    .iter()
                    .map(|(k, v)| Ok((k.clone(), self.node(v)?)))
                    .collect::<Result<_, ConfigError>>()?,
            ),
            other => other.clone(),
        };
        Ok(Node::new(value, node.mark.clone()))
    }

    /// `${name}` inside a longer string; `$${` is a literal `${`.
    fn text(&self, text: &str, mark: &Mark) -> Result<String, ConfigError> {
        let mut out = String::with_capacity(text.len());
        let mut rest = text;
        while let Some(i) = rest.find('$') {
            out.push_str(&rest[..i]);
            let after = &rest[i + 1..];
            if let Some(tail) = after.strip_prefix("${") {
                out.push_str("${");
                rest = tail;
            } else if let Some(tail) = after.strip_prefix('{') {
                let Some(end) = tail.find('}') else {
                    return Err(ConfigError::new(
                        mark,
                        "unclosed `${` (write `$${` for a literal `${`)",
                    ));
                };
                let value = self.lookup(&tail[..end], mark)?;
                let Some(s) = value.scalar_text() else {
                    return Err(ConfigError::new(
                        mark,
                        format!(
                            "param `{}` is {} and cannot be part of a string",
                            &tail[..end],
                            value.kind()
                        ),
                    ));
                };
                out.push_str(&s);
                rest = &tail[end + 1..];
            } else {
                out.push('$');
                rest = after;
            }
        }
        out.push_str(rest);
        Ok(out)
    }
}

/// `name` if `text` is exactly `${name}`.
fn whole_reference(text: &str) -> Option<&str> {
    let name = text.strip_prefix("${")?.strip_suffix('}')?;
    (!name.contains(['{', '}', '$'])).then_some(name)
}

fn stage_spec(
    id: &str,
    mark: &Mark,
    node: &Node,
    subst: &Substitution,
) -> Result<StageSpec, Vec<ConfigError>> {
    let mut errors = vec![];
    let items = node.as_map().unwrap_or_default();
    let mut type_name = None;
    let mut inputs = vec![];
    let mut dump = None;
    let mut options = vec![];
    let mut option_params = vec![];
    for (k, v) in items {
        let key = k.scalar_text().unwrap_or_default();
        match key.as_str() {
            "type" => match v.as_str() {
                Some(t) => type_name = Some((t.to_string(), v.mark.clone())),
                None => errors
                    .push(ConfigError::new(&v.mark, "`type` must be a stage type name").stage(id)),
            },
            "inputs" => match &v.value {
                Value::Str { text, .. } => inputs.push((text.clone(), v.mark.clone())),
                Value::Seq(list) => {
                    for item in list {
                        match item.as_str() {
                            Some(s) => inputs.push((s.to_string(), item.mark.clone())),
                            None => errors.push(
                                ConfigError::new(
                                    &item.mark,
                                    format!("an input is a stage id, found {}", item.kind()),
                                )
                                .stage(id),
                            ),
                        }
                    }
                }
                Value::Null => {}
                _ => errors.push(
                    ConfigError::new(&v.mark, "`inputs` must be a list of stage ids").stage(id),
                ),
            },
            "dump" => match subst.node(v) {
                Ok(n) => match &n.value {
                    Value::Str { text, .. } if text.is_empty() => {}
                    Value::Null => {}
                    Value::Str { text, .. } => dump = Some((PathBuf::from(text), n.mark.clone())),
                    _ => errors.push(
                        ConfigError::new(&v.mark, "`dump` must be a .las or .laz path").stage(id),
                    ),
                },
                Err(e) => errors.push(e.stage(id)),
            },
            _ => {
                if let Some(param) = v.as_str().and_then(whole_reference) {
                    option_params.push((key.clone(), param.to_string()));
                }
                match subst.node(v) {
                    Ok(n) => options.push((k.clone(), n)),
                    Err(e) => errors.push(e.stage(id)),
                }
            }
        }
    }
    let Some((type_name, type_mark)) = type_name else {
        errors.push(
            ConfigError::new(mark, "the stage has no `type`")
                .stage(id)
                .help("add `type: NAME` (`bedscan stages` lists them)"),
        );
        return Err(errors);
    };
    if !errors.is_empty() {
        return Err(errors);
    }
    Ok(StageSpec {
        id: id.to_string(),
        mark: mark.clone(),
        type_name,
        type_mark,
        inputs,
        dump,
        options: Node::new(Value::Map(options), node.mark.clone()),
        option_params,
    })
}
