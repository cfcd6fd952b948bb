//! Planning: builds every stage from its options, checks the graph (inputs exist, no cycle,
//! port types fit, dumps only where there is a cloud) and orders it. A [`Plan`] is what
//! `bedscan validate` checks and what [`Plan::run`](crate::exec) executes.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use petgraph::algo::{tarjan_scc, toposort};
use petgraph::graph::{DiGraph, NodeIndex};

use crate::config::{did_you_mean, ConfigError, ConfigErrors, Pipeline, StageSpec};
use crate::data::{Need, PortType, Ports};
use crate::error::StageError;
use crate::registry::{BuildError, DynStage, Registry};
use crate::stage::BuildContext;

/// A stage ready to run.
#[derive(Clone)]
pub struct PlannedStage {
    pub spec: StageSpec,
    pub stage: Arc<dyn DynStage>,
    pub ports: Ports,
    /// Indices (into [`Plan::stages`]) of the upstream stages, in `inputs` order.
    pub upstream: Vec<usize>,
    /// Indices of the stages that consume this one.
    pub downstream: Vec<usize>,
}

/// A checked pipeline.
#[derive(Clone)]
pub struct Plan {
    pub pipeline: Pipeline,
    /// In pipeline-file order.
    pub stages: Vec<PlannedStage>,
    /// Stage indices in a topological order.
    pub order: Vec<usize>,
    /// The DAG: node weight = stage index, edge weight = the types the edge carries.
    pub graph: DiGraph<usize, Vec<PortType>>,
    /// Problems that do not stop a run (an output nobody uses).
    pub warnings: Vec<ConfigError>,
}

impl Pipeline {
    /// Builds and checks every stage for a run.
    pub fn plan(&self, registry: &Registry) -> Result<Plan, ConfigErrors> {
        self.plan_with(registry, false)
    }

    /// Everything `bedscan validate` checks, without opening costly inputs.
    pub fn validate(&self, registry: &Registry) -> Result<Plan, ConfigErrors> {
        self.plan_with(registry, true)
    }

    fn plan_with(&self, registry: &Registry, validate_only: bool) -> Result<Plan, ConfigErrors> {
        let mut errors = vec![];
        let mut warnings = vec![];
        let mut built: Vec<Option<(Arc<dyn DynStage>, Ports)>> = vec![];
        for spec in &self.stages {
            built.push(
                match build_stage(
                    spec,
                    registry,
                    validate_only,
                    pipeline_dir(&self.file),
                    &mut warnings,
                ) {
                    Ok(b) => Some(b),
                    Err(e) => {
                        errors.push(e);
                        None
                    }
                },
            );
        }

        // Edges; unknown inputs are reported at the input's position.
        let mut graph = DiGraph::new();
        let nodes: Vec<NodeIndex> = (0..self.stages.len()).map(|i| graph.add_node(i)).collect();
        let mut upstream = vec![vec![]; self.stages.len()];
        // Ids to indices once: the lookups stay linear in the stages (the first of a
        // duplicated id, as before; duplicates are reported by the loader).
        let mut index: std::collections::HashMap<&str, usize> = Default::default();
        for (i, spec) in self.stages.iter().enumerate() {
            index.entry(spec.id.as_str()).or_insert(i);
        }
        for (i, spec) in self.stages.iter().enumerate() {
            for (input, mark) in &spec.inputs {
                match index.get(input.as_str()).copied() {
                    Some(j) if upstream[i].contains(&j) => errors.push(
                        ConfigError::new(mark, format!("input `{input}` is listed twice"))
                            .stage(&spec.id),
                    ),
                    Some(j) => {
                        upstream[i].push(j);
                        graph.add_edge(nodes[j], nodes[i], vec![]);
                    }
                    None => {
                        let ids = self.stages.iter().map(|s| s.id.as_str());
                        let help = did_you_mean(input, ids)
                            .unwrap_or_else(|| "inputs name stage ids of this pipeline".into());
                        errors.push(
                            ConfigError::new(mark, format!("unknown input `{input}`"))
                                .stage(&spec.id)
                                .help(help),
                        );
                    }
                }
            }
        }

        let order = match toposort(&graph, None) {
            Ok(order) => order.into_iter().map(|n| graph[n]).collect(),
            Err(_) => {
                errors.extend(cycle_errors(self, &graph));
                vec![]
            }
        };

        // Port types, once every stage of an edge was built.
        for (i, spec) in self.stages.iter().enumerate() {
            let Some((_, ports)) = &built[i] else {
                continue;
            };
            let ups: Vec<(usize, &Ports)> = upstream[i]
                .iter()
                .filter_map(|&j| built[j].as_ref().map(|(_, p)| (j, p)))
                .collect();
            if ups.len() < upstream[i].len() || upstream[i].len() < spec.inputs.len() {
                continue; // an upstream stage failed to build or is unknown: already reported
            }
            errors.extend(check_ports(self, spec, ports, &ups));
            if let Some((path, mark)) = &spec.dump {
                if !ports.outputs.contains(&PortType::Cloud) {
                    errors.push(
                        ConfigError::new(mark, "`dump` needs a stage that outputs a cloud")
                            .stage(&spec.id)
                            .help(format!(
                                "`{}` outputs {}",
                                spec.type_name,
                                type_list(&ports.outputs)
                            )),
                    );
                }
                let ext = path
                    .extension()
                    .and_then(|e| e.to_str())
                    .map(str::to_ascii_lowercase);
                if !matches!(ext.as_deref(), Some("las") | Some("laz")) {
                    errors.push(
                        ConfigError::new(
                            mark,
                            format!("dump path {} must end in .las or .laz", path.display()),
                        )
                        .stage(&spec.id),
                    );
                }
            }
        }
        if !errors.is_empty() {
            return Err(ConfigErrors(errors));
        }

        let mut downstream = vec![vec![]; self.stages.len()];
        for (i, ups) in upstream.iter().enumerate() {
            for &j in ups {
                downstream[j].push(i);
            }
        }
        for e in graph.edge_indices().collect::<Vec<_>>() {
            let (a, b) = graph.edge_endpoints(e).expect("edge exists");
            let (from, to) = (graph[a], graph[b]);
            let from_ports = &built[from].as_ref().expect("built").1;
            let to_ports = &built[to].as_ref().expect("built").1;
            graph[e] = carried(from_ports, to_ports);
        }
        let stages: Vec<PlannedStage> = self
            .stages
            .iter()
            .zip(built)
            .zip(upstream.into_iter().zip(downstream))
            .map(|((spec, b), (upstream, downstream))| {
                let (stage, ports) = b.expect("every stage built");
                let final_result = ports
                    .outputs
                    .iter()
                    .any(|t| matches!(t, PortType::Measurement | PortType::Calibration));
                if downstream.is_empty() && spec.dump.is_none() && !final_result {
                    warnings.push(
                        ConfigError::new(
                            &spec.mark,
                            "the stage's output is not used by any stage and not dumped",
                        )
                        .stage(&spec.id)
                        .help("add `dump: PATH.las`, use it as an input, or remove the stage"),
                    );
                }
                PlannedStage {
                    spec: spec.clone(),
                    stage,
                    ports,
                    upstream,
                    downstream,
                }
            })
            .collect();
        Ok(Plan {
            pipeline: self.clone(),
            stages,
            order,
            graph,
            warnings,
        })
    }
}

/// The directory of a pipeline file, as `${pipeline_dir}` has it.
fn pipeline_dir(file: &Path) -> PathBuf {
    file.parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."))
        .to_path_buf()
}

/// Builds one stage; what its options leave to the run (`BuildContext::defer_to_run`, only
/// under validate) goes to `warnings`.
fn build_stage(
    spec: &StageSpec,
    registry: &Registry,
    validate_only: bool,
    pipeline_dir: PathBuf,
    warnings: &mut Vec<ConfigError>,
) -> Result<(Arc<dyn DynStage>, Ports), ConfigError> {
    let Some(ty) = registry.get(&spec.type_name) else {
        let help = did_you_mean(&spec.type_name, registry.names())
            .unwrap_or_else(|| "`bedscan stages` lists the stage types".into());
        return Err(ConfigError::new(
            &spec.type_mark,
            format!("unknown stage type `{}`", spec.type_name),
        )
        .stage(&spec.id)
        .help(help));
    };
    let ctx = BuildContext {
        stage_id: spec.id.clone(),
        validate_only,
        pipeline_dir: Some(pipeline_dir),
        ..Default::default()
    };
    let result = ty.build(&spec.options, &ctx);
    for e in std::mem::take(&mut *ctx.deferred.lock().unwrap_or_else(|p| p.into_inner())) {
        warnings.push(stage_config_error(spec, &e, Some("a run needs this")));
    }
    match result {
        Ok(stage) => {
            let stage: Arc<dyn DynStage> = Arc::from(stage);
            let ports = stage.ports();
            Ok((stage, ports))
        }
        Err(BuildError::Options(e)) => {
            let mark = e.mark.clone().unwrap_or_else(|| spec.mark.clone());
            Err(
                ConfigError::new(&mark, format!("{} option: {}", spec.type_name, e.message))
                    .stage(&spec.id)
                    .help(match &e.help {
                        Some(h) => format!(
                            "{h} (`bedscan stages {}` lists the options)",
                            spec.type_name
                        ),
                        None => format!("`bedscan stages {}` lists its options", spec.type_name),
                    }),
            )
        }
        Err(BuildError::Stage(e)) => Err(stage_config_error(spec, &e, None)),
    }
}

/// A stage's error as a configuration problem at the option it blames, with the params that
/// set the options it names; `prefix` goes before the message.
fn stage_config_error(spec: &StageSpec, e: &StageError, prefix: Option<&str>) -> ConfigError {
    let message = match prefix {
        Some(p) => format!("{p}: {e}"),
        None => e.to_string(),
    };
    let error = ConfigError::new(&option_mark(spec, e), message).stage(&spec.id);
    match stage_error_help(spec, e) {
        Some(help) => error.help(help),
        None => error,
    }
}

/// Where an error of a stage points: the option it blames, else the stage.
pub(crate) fn option_mark(spec: &StageSpec, e: &StageError) -> crate::yaml::Mark {
    match e {
        StageError::Param { param, .. } => spec.option_mark(param),
        _ => spec.mark.clone(),
    }
}

/// Which pipeline params set the options an error names ([`StageSpec::param_help`]).
pub(crate) fn stage_error_help(spec: &StageSpec, e: &StageError) -> Option<String> {
    match e {
        StageError::Param { param, message } => spec.param_help(param, message),
        _ => None,
    }
}

fn type_list(types: &[PortType]) -> String {
    if types.is_empty() {
        return "nothing".into();
    }
    types
        .iter()
        .map(|t| t.name())
        .collect::<Vec<_>>()
        .join(" + ")
}

/// The types an edge carries: what the producer outputs and the consumer takes.
fn carried(from: &Ports, to: &Ports) -> Vec<PortType> {
    from.outputs
        .iter()
        .copied()
        .filter(|t| to.inputs.iter().any(|p| p.ty == *t))
        .collect()
}

fn check_ports(
    p: &Pipeline,
    spec: &StageSpec,
    ports: &Ports,
    ups: &[(usize, &Ports)],
) -> Vec<ConfigError> {
    let mut errors = vec![];
    if ports.inputs.is_empty() && !ups.is_empty() {
        let mark = &spec.inputs[0].1;
        return vec![ConfigError::new(
            mark,
            format!("`{}` is a source stage and takes no inputs", spec.type_name),
        )
        .stage(&spec.id)
        .help("remove `inputs:`")];
    }
    // Every input must give the stage something it consumes.
    for (k, (j, up)) in ups.iter().enumerate() {
        if carried(up, ports).is_empty() {
            let up_spec = &p.stages[*j];
            let takes: Vec<PortType> = ports.inputs.iter().map(|i| i.ty).collect();
            errors.push(
                ConfigError::new(
                    &spec.inputs[k].1,
                    format!(
                        "type mismatch: input `{}` ({}) outputs {}, but `{}` takes {}",
                        up_spec.id,
                        up_spec.type_name,
                        type_list(&up.outputs),
                        spec.type_name,
                        type_list(&takes)
                    ),
                )
                .stage(&spec.id),
            );
        }
    }
    if !errors.is_empty() {
        return errors; // counting providers would only repeat the mismatch
    }
    for port in &ports.inputs {
        let providers: Vec<usize> = ups
            .iter()
            .enumerate()
            .filter(|(_, (_, u))| u.outputs.contains(&port.ty))
            .map(|(k, _)| k)
            .collect();
        let problem = match port.need {
            Need::One if providers.is_empty() => Some(format!(
                "needs a {} input, and no input provides one",
                port.ty.name()
            )),
            Need::One | Need::Optional if providers.len() > 1 => {
                let names: Vec<&str> = providers
                    .iter()
                    .map(|&k| spec.inputs[k].0.as_str())
                    .collect();
                Some(format!(
                    "takes one {} input, but {} provide one",
                    port.ty.name(),
                    names.join(" and ")
                ))
            }
            _ => None,
        };
        if let Some(problem) = problem {
            let mark = match providers.get(1) {
                Some(&k) => spec.inputs[k].1.clone(),
                None => spec
                    .inputs
                    .first()
                    .map_or_else(|| spec.mark.clone(), |i| i.1.clone()),
            };
            errors.push(ConfigError::new(&mark, problem).stage(&spec.id));
        }
    }
    errors
}

/// One error per cycle, printed as the chain `a -> b -> a` at the first stage's `inputs`.
fn cycle_errors(p: &Pipeline, graph: &DiGraph<usize, Vec<PortType>>) -> Vec<ConfigError> {
    let mut errors = vec![];
    for scc in tarjan_scc(graph) {
        let self_loop = scc.len() == 1 && graph.contains_edge(scc[0], scc[0]);
        if scc.len() < 2 && !self_loop {
            continue;
        }
        // The shortest way back to the stage first in the file (BFS inside the SCC).
        let start = *scc.iter().min_by_key(|n| graph[**n]).expect("non-empty");
        let mut parent: std::collections::HashMap<NodeIndex, NodeIndex> = Default::default();
        let mut queue = std::collections::VecDeque::from([start]);
        'bfs: while let Some(n) = queue.pop_front() {
            let mut next: Vec<NodeIndex> = graph.neighbors(n).filter(|m| scc.contains(m)).collect();
            next.sort_by_key(|m| graph[*m]);
            for m in next {
                if m == start {
                    parent.insert(start, n);
                    break 'bfs;
                }
                if let std::collections::hash_map::Entry::Vacant(e) = parent.entry(m) {
                    e.insert(n);
                    queue.push_back(m);
                }
            }
        }
        let mut chain = vec![start];
        let mut current = parent[&start];
        while current != start {
            chain.push(current);
            current = parent[&current];
        }
        chain.push(start);
        chain.reverse();
        let names: Vec<&str> = chain
            .iter()
            .map(|n| p.stages[graph[*n]].id.as_str())
            .collect();
        // Report at the input entry of the second stage that names the first (where the loop closes).
        let closing = &p.stages[graph[chain[1]]];
        let mark = closing
            .inputs
            .iter()
            .find(|(id, _)| id == names[0])
            .map_or_else(|| closing.mark.clone(), |(_, m)| m.clone());
        errors.push(
            ConfigError::new(&mark, format!("cycle: {}", names.join(" -> ")))
                .stage(&closing.id)
                .help("a pipeline is a DAG: remove one of these inputs"),
        );
    }
    errors
}

fn edge_label(plan: &Plan, from: usize, to: usize) -> String {
    let from_ports = &plan.stages[from].ports;
    let to_ports = &plan.stages[to].ports;
    type_list(&carried(from_ports, to_ports))
}

/// The DAG in Graphviz dot (`bedscan graph --format dot`). Dumps are note-shaped nodes.
pub fn to_dot(plan: &Plan) -> String {
    let esc = |s: &str| s.replace('\\', "\\\\").replace('"', "\\\"");
    let q = |s: &str| format!("\"{}\"", esc(s));
    let mut out = format!(
        "digraph {} {{\n  rankdir=LR;\n  node [shape=box, fontname=\"monospace\"];\n",
        q(&plan.pipeline.name)
    );
    for s in &plan.stages {
        // `\n` is dot's line break inside a label.
        let label = format!("\"{}\\n({})\"", esc(&s.spec.id), esc(&s.spec.type_name));
        out += &format!("  {} [label={label}];\n", q(&s.spec.id));
    }
    for (i, s) in plan.stages.iter().enumerate() {
        for &j in &s.upstream {
            out += &format!(
                "  {} -> {} [label={}];\n",
                q(&plan.stages[j].spec.id),
                q(&s.spec.id),
                q(&edge_label(plan, j, i))
            );
        }
        if let Some((path, _)) = &s.spec.dump {
            let node = format!("dump:{}", s.spec.id);
            out += &format!(
                "  {} [shape=note, label={}];\n",
                q(&node),
                q(&path.display().to_string())
            );
            out += &format!("  {} -> {} [style=dashed];\n", q(&s.spec.id), q(&node));
        }
    }
    out + "}\n"
}

/// The DAG as a Mermaid flowchart (`bedscan graph --format mermaid`).
pub fn to_mermaid(plan: &Plan) -> String {
    let esc = |s: &str| s.replace('"', "#quot;");
    let mut out = String::from("flowchart LR\n");
    for (i, s) in plan.stages.iter().enumerate() {
        out += &format!(
            "  s{i}[\"{}<br/>({})\"]\n",
            esc(&s.spec.id),
            esc(&s.spec.type_name)
        );
    }
    for (i, s) in plan.stages.iter().enumerate() {
        for &j in &s.upstream {
            out += &format!("  s{j} -->|{}| s{i}\n", edge_label(plan, j, i));
        }
        if let Some((path, _)) = &s.spec.dump {
            out += &format!(
                "  d{i}[/\"{}\"/]\n  s{i} -.-> d{i}\n",
                esc(&path.display().to_string())
            );
        }
    }
    out
}
